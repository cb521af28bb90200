"""The paper's evaluation protocol.

``config`` (what to run), ``runner`` (the episodes, in parallel), ``results`` (steps,
episodes, JSON), ``report`` (the Markdown tables and the headline), ``headline`` (the
README's generated block) and ``tactile`` (the tactile models' own evaluation).
"""
