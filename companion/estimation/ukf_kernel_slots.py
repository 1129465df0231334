"""The slots the compiled IMU interval (ukf_kernel) and the filter (ukf) share: the
interval's outcome codes, where the airframe's constants and the state's blocks sit in the arrays it is
given, and its signature. The kernel compiles these in, so the compiled module's name covers this file
(ukf_kernel_api.SOURCES). A module of its own so that the kernel and its loader do not import each other
(issue 25, point 14)."""

# what an interval came to (WindUKF._imu_step_compiled maps each to the numpy steps' handling)
FUSED = 0  # the sample fused
PROPAGATED = 1  # not a measurement (a split point): propagated only
GATED = 2  # the sample outside its chi-square gate
NOT_PD = 3  # the joint covariance not positive definite: the sample refused
SINGULAR = 4  # Pyy + R not positive definite: the filter resets
NONFINITE = 5  # a non-finite correction or posterior: the filter resets
NEEDS_REPAIR = 6  # P not positive definite: the caller repairs its factor and calls again
UNSOLVED = 7  # the kinematic interval: P- not positive definite, so the smoother's gain is left to the caller

# model[...]: the airframe's constants, fixed for a filter
M_INV_MASS, M_G, M_NEG_HALF_RHO_CD, M_K_LIN, M_OFFSET, M_FORCE_DIST = 0, 1, 2, 5, 8, 11
MODEL_SIZE = 14
# layout[...]: where the Euclidean blocks start in the flat mean (-1: not carried)
L_POS, L_VEL, L_WIND, L_DIST, L_BIAS, L_SCALE = 0, 1, 2, 3, 4, 5
LAYOUT_SIZE = 6

# imu_interval's types, for the ahead-of-time module (numba's signature syntax)
SIGNATURE = (
    "Tuple((int64, float64, float64[::1], float64[:,::1], float64[:,::1], float64[:,::1], float64[::1]))("
    "float64[::1], float64[:,::1], float64[:,::1], float64[:,::1], boolean, boolean, float64, float64[::1], "
    "float64[::1], float64[::1], float64[::1], float64, float64, float64, float64, float64[:,::1], "
    "float64[:,::1], float64[:,::1], float64[::1], int64[::1], float64, float64[::1], float64, float64, float64)")

# kinematic_interval's (the identification's INS)
KINEMATIC_SIGNATURE = (
    "Tuple((int64, float64[::1], float64[:,::1], float64[:,::1], float64[:,::1], float64[:,::1]))("
    "float64[::1], float64[:,::1], float64[:,::1], float64[:,::1], boolean, float64, float64[::1], float64[::1], "
    "float64[::1], float64[::1], float64, float64[:,::1], float64[:,::1], float64[:,::1], float64, boolean)")
