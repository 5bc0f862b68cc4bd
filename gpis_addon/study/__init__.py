"""The error study: MSE against run time for each method and setting, its
statistics, its tables and plot, and the built-in scenes
(``python -m gpis_addon.study``)."""

from .run import StudyOptions, StudyResult, run_study

__all__ = ["StudyOptions", "StudyResult", "run_study"]
