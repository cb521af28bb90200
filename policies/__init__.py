"""Policies, their evaluation and the ``tacgraph`` command line.

``scripted`` (the policy protocol, the paper's fixed pokes, random pokes, the registry),
``info_gain`` (active touch), ``learned`` (a trained SB3 model), ``train`` (training one),
``evaluation`` (the paper's protocol and its tables), ``bench`` (timings), ``stamp`` and
``markdown`` (what the generated pages share), ``cli`` (``tacgraph``).
"""
