"""The predictors on held-out vehicles, their report and its figures.

Errors in metres by horizon and style with bootstrap intervals (:mod:`.metrics`), the report
(:mod:`.evaluate`) and its figures (:mod:`.figures`).
"""
