"""Stage 1: SfM maps (pycolmap), drone-frame calibration, localization and PID maths.

Modules: ``features`` (reading, CLAHE, SIFT), ``matching`` (mutual NN + ratio), ``retrieval`` (VLAD
learnt from the map), ``mapstore`` (versioned map folders), ``mapping`` (build, quality gate, register
new images, update, targets), ``localize`` (``Localizer``, ``localize_files``), ``calibration``
(Eq. 1–2), ``pid`` (controllers).
"""
