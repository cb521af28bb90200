"""The TacGraph estimator, one idea a module.

``config`` (its settings), ``particles`` (the initial rest poses, which the baselines share),
``samples`` (h2's object samples and the contact guess), ``graph`` (one particle's factor graph
and iSAM2), ``schedule`` (which particles are redone, retired and kept: pure rules) and
``estimator`` (``TacGraph``, which puts them together).
"""
