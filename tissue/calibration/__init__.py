"""Calibration from measurements: fit physics parameters to tracked points.

    measurement   the measurement file schema (pydantic; docs/measurement.schema.json)
    parameters    fit parameter names (structural.k, virtual.creep.1, ...) and bounds
    problem       residuals and Jacobian (static solves with IFT gradients, time series)
    stats         standard errors, correlation matrix, identifiability warnings
    calibrate     calibrate() (multi-start least squares), synthetic_measurement()
    report        the ``tissue calibrate`` command: summary, plot, fitted scene
"""

from tissue.calibration.calibrate import calibrate, fitted_scene, synthetic_measurement
from tissue.calibration.measurement import Measurement, load_measurement, measurement_from_dict

__all__ = ["Measurement", "calibrate", "fitted_scene", "load_measurement",
           "measurement_from_dict", "synthetic_measurement"]
