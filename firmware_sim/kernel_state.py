"""What the compiled kernels (:mod:`vimu.firmware_sim.kernels`) and their callers share: the outcome codes of an EKF
update and the layouts of the state arrays the kernels work on. Constants only (imported by both sides, importing
nothing)."""

# update outcomes (the Python side counts them as the numpy path does)
SKIPPED = 0  #: S singular or not positive definite, or the innovation not finite
REJECTED = 1  #: beyond the gate
ACCEPTED = 2
DEWEIGHTED = 3  #: beyond the gate for long: taken with its noise inflated onto the gate
DEWEIGHT_SKIPPED = 4  #: beyond the gate for long, and the inflated S singular
MAGNITUDE = 5  #: a magnetometer sample whose magnitude is off the reference

# the ahrs state, one float64 array (flags 0.0 / 1.0): q_gyr, q_acc, the heading offset delta and whether it is
# known, the gyro bias, the inclination low-pass (its state per axis, primed, the dt and coefficients it holds),
# the rest detector's low-passed gyro and accelerometer (primed), the time at rest, at rest, started
Q_GYR, Q_ACC, DELTA, HEADING_KNOWN, BIAS = 0, 4, 8, 9, 10
LP_S, LP_PRIMED, LP_DT, LP_B, LP_A = 13, 19, 20, 21, 24
REST_G, REST_A, REST_PRIMED, REST_T, AT_REST, STARTED = 26, 29, 32, 33, 34, 35
AHRS_STATE = 36

# the BMI160 chain's state: offsets and current drift [accel g x3, gyro deg/s x3], whether it drifts, full scale
# and sensitivity (accel, gyro), the low-pass coefficients (b0, b1, b2, a1, a2: accel, gyro), its state [z1 x6,
# z2 x6] and whether it is primed, the white noise sigmas and whether there is any
B_OFF, B_DRIFT, B_DRIFTING, B_FS, B_SENS = 0, 6, 12, 13, 15
B_LPA, B_LPG, B_Z, B_PRIMED, B_SIGMA, B_NOISY = 17, 22, 27, 39, 40, 42
BMI_STATE = 43
