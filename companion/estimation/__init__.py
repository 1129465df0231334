"""Estimators of wind and vehicle state. Process and measurement models live apart from the filter
machinery; nothing here knows of MAVLink or of the simulator."""
