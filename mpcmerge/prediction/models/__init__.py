"""The predictors behind the :class:`~mpcmerge.prediction.base.Predictor` protocol.

Window predictors (:mod:`.core`), the kinematic baselines and the oracle (:mod:`.kinematic`), the
transformer and the LSTM (:mod:`.transformer`, :mod:`.lstm`, wrapped by :mod:`.neural`, trained by
the loop of :mod:`.fit`), and :mod:`.refresh` (any of them at a lower rate than the planner).
Importing this package does not import torch; :mod:`.neural`, :mod:`.fit`, :mod:`.transformer`
and :mod:`.lstm` do.
"""
