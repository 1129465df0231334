"""The service told the SITL's own airframe, as a perfect calibration would give it (model.airframe.Airframe.
exactly_known): every part identified, no uncertainty left in the drag law or the accelerometer's offset. A test
that hands the service the plant's truth says so with this, or the wind's sigma carries a prior's uncertainty
(estimation.model_error) and the vertical is not claimed."""

PARTS = '["thrust", "drag_z", "drag_xy", "accel_offset"]'
EXACT_CALIBRATION_TOML = (f"[airframe.calibration]\nidentified = {PARTS}\ndrag_rel_std = 0.0\n"
                          "accel_offset_std_mps2 = 0.0\n")
