"""``irfix-lab bench``: the paper's matching (§4.1–4.2) and localization (§4.3) benchmarks.

Modules, one per stage (pure functions on frozen dataclasses; file I/O only in ``datasets``
and ``report``):

- ``geometry``: homography conventions, synthetic viewpoint tilts, footprints, IoU.
- ``metrics``: TP/FP/TN/FN rules, precision/recall/F1, error statistics, haversine.
- ``datasets``: the real cross-modal pairs, the declared split, bring-your-own pairs.
- ``methods`` / ``peers``: feature extractors behind one interface (LLFE, OpenCV, XFeat, ALIKED).
- ``matching`` / ``localization``: the two benchmarks.
- ``report``: markdown tables, JSON and PNG plots.
"""
