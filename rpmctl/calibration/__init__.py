"""Calibration: collect (drive the path, average the encoders), identify (DE + refinement),
validate (AJ-RMSE on the validation circle), report (profile, JSON, figures)."""
