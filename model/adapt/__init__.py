"""Label-free adaptation of the CFNet weights to a fleet's own cameras (issue 24, docs/adapt.md).

:mod:`~model.adapt.losses` holds the self-supervised losses.
"""
