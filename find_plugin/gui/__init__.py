"""The experiment windows: PyMeasure ManagedWindows with pyqtgraph tabs (the only Qt code).

:mod:`.windows` (FocusWindow, TrackWindow, SurveyWindow and ``main``), :mod:`.plots` (the
focus, track and survey tabs) and :mod:`.results_tab` (what the tabs share).
"""
