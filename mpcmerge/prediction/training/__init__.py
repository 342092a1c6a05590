"""Training the predictors of a data folder into a model folder, and loading them back.

:mod:`.pipeline`: ``train_models``, ``load_models``, ``load_default_predictor``.
"""
