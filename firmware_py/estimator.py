"""State estimation from the wheel encoders: a filterpy Kalman filter per wheel, then odometry.

Data flow, one update per received feedback set (SYSTEM.md, the loop):

* :class:`WheelStateEstimator` — one :class:`filterpy.kalman.KalmanFilter` per wheel, state
  [φ, ω] (wheel angle, unwrapped [rad]; wheel speed [rad/s]). Input: the three commanded wheel torques τ,
  through the θ-independent wheel-space input matrix (1/r) M_w, M_w = P(θ) G(θ) (CONTROL.md §1, eq. 2, 6).
  Measurement: the encoder angle (wrapped or not) and, where the drive reports one, the speed.
* :class:`OmniOdometry` — eq. 2 inverted: q̇ = r P(θ)⁻¹ ω_w, and the pose from the measured encoder-angle
  increments, Δq = r P(θ_mid)⁻¹ Δφ.
* :class:`StateEstimator` — the façade the loop uses: ``reset(x1_0, x2_0)``, then
  ``update(t, wheel_angle, wheel_speed, tau_cmd)`` writing into the preallocated ``x1`` = [x, y, θ] and
  ``x2`` = [vx, vy, ω].

All arrays are allocated at construction; ``update`` writes into them. filterpy itself allocates a few small
arrays per predict/update (it rebinds ``x`` and ``P``); that cost is measured by ``tools/bench_estimator.py``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from filterpy.kalman import KalmanFilter

from firmware_py.model import RobotParams, input_matrix, wheel_matrix

TWO_PI = 2.0 * math.pi

FloatSeq = Sequence[float] | np.ndarray


def wheel_input_matrix(p: RobotParams) -> np.ndarray:
    """M_w = P(θ) G(θ) = P(θ) diag(b1, b1, b2/L) P(θ)ᵀ, independent of θ (eq. 2, 6).

    M_w[i, j] = b1 cos(α_i − α_j) + b2 L, so the wheel accelerations caused by the torques are
    ω̇_w = (1/r) M_w τ (+ friction and coupling terms, which the estimator treats as process noise).

    Parameters
    ----------
    p : RobotParams
        Nominal parameters.

    Returns
    -------
    ndarray, shape (3, 3)
        M_w [1/(kg·m)]; (1/r) M_w τ is in rad/s² for τ in N·m.
    """
    return wheel_matrix(0.0, p.L) @ input_matrix(0.0, p)


class WheelStateEstimator:
    """Three per-wheel Kalman filters (filterpy), state [φ, ω], input τ, measurement angle (+ speed).

    Per wheel i, between two updates dt apart, with the torques held (zero-order hold):

        φ⁺ = φ + dt ω + ½ dt² a_i,    ω⁺ = ω + dt a_i,    a_i = (1/r) Σ_j M_w[i, j] τ_j

    i.e. F = [[1, dt], [0, 1]], B = [½ dt², dt]ᵀ (1/r) M_w[i, :], u = τ. Everything else that accelerates
    the wheel (viscous friction, the ω-coupling of eq. 6, Ṗ q̇, disturbances, parameter error) is modelled
    as white acceleration noise of spectral density ``accel_psd``: Q = q [[dt³/3, dt²/2], [dt²/2, dt]].
    F, B and Q are shared buffers, rebuilt in place only when dt moves by more than ``dt_rtol``.

    Parameters
    ----------
    params : RobotParams
        Nominal robot parameters (only r, L, b1, b2 are used; not the friction c).
    encoder_cpr : int
        Encoder counts per motor revolution (ODrive: the encoder's CPR; DJI M3508: 8192).
    gear_ratio : float
        Motor revolutions per wheel revolution (≥ 1; 1 for direct drive, ≈ 19.2 for the M3508).
    wrapped_angle : bool
        False: the angle input is continuous (ODrive ``pos_estimate`` · 2π / gear_ratio) [rad, wheel side].
        True: the angle input is the motor-shaft angle mapped to the wheel side, wrapping once per motor
        revolution, i.e. in [0, 2π/gear_ratio) (DJI: ``angle`` counts · 2π / (8192 · gear_ratio)); it is
        unwrapped against the filter's prediction, which is valid while the prediction error stays below half
        a motor revolution (≈ 0.08 rad of wheel at gear ratio 19).
    angle_sigma : float or None
        Standard deviation of the angle measurement [rad, wheel side]. None: the quantisation noise of one
        count, (2π / (encoder_cpr · gear_ratio)) / √12.
    speed_sigma : float
        Standard deviation of the speed measurement [rad/s, wheel side] (ODrive ``vel_estimate`` noise, or the
        DJI 1-rpm resolution, 2π/60/gear_ratio/√12, plus its jitter).
    accel_psd : float
        Spectral density q of the unmodelled wheel acceleration [(rad/s²)²/Hz = rad²/s³]. The default, 0.1,
        suits the paper robot (CONTROL.md §5): friction + coupling ≲ 0.3 rad/s², τ_d ≲ 2.5 rad/s² but slow;
        with an 8192-cpr encoder at 1 kHz the wheel-speed error is then ≈ 0.013 rad/s RMS, and an unmodelled
        0.3 N·m torque step biases it by only ≈ 0.002 rad/s (below the noise — hence no bias state). Raise it
        for drives with Coulomb friction, backlash or cogging (faster, noisier); lower it for smoother output.
    init_speed_sigma : float
        Standard deviation of the initial wheel speed [rad/s] (the speed given to :meth:`start`).
    dt_rtol : float
        Relative change of dt that triggers rebuilding F, B and Q. With 0.02 at 1 kHz and |ω| ≤ 5 rad/s the
        stale-dt prediction error is ≤ 1e-4 rad, below one count of an 8192-cpr encoder.
    """

    def __init__(
        self,
        params: RobotParams,
        *,
        encoder_cpr: int = 8192,
        gear_ratio: float = 1.0,
        wrapped_angle: bool = False,
        angle_sigma: float | None = None,
        speed_sigma: float = 0.05,
        accel_psd: float = 0.1,
        init_speed_sigma: float = 0.5,
        dt_rtol: float = 0.02,
    ) -> None:
        if encoder_cpr <= 0 or gear_ratio <= 0.0 or speed_sigma <= 0.0 or accel_psd <= 0.0:
            raise ValueError("encoder_cpr, gear_ratio, speed_sigma and accel_psd must be > 0")
        self.params = params
        self.gear_ratio = float(gear_ratio)
        #: Wrap period of the angle input [rad, wheel side]; 0 when the input is continuous.
        self.angle_period = TWO_PI / self.gear_ratio if wrapped_angle else 0.0
        resolution = TWO_PI / (encoder_cpr * self.gear_ratio)
        self.angle_sigma = resolution / math.sqrt(12.0) if angle_sigma is None else float(angle_sigma)
        self.speed_sigma = float(speed_sigma)
        self.accel_psd = float(accel_psd)
        self.init_speed_sigma = float(init_speed_sigma)
        self.dt_rtol = float(dt_rtol)

        #: (1/r) M_w: wheel acceleration [rad/s²] per N·m of each torque, from the nominal parameters.
        self.Mw_r = wheel_input_matrix(params) / params.r
        #: Estimated wheel angles φ [rad] (unwrapped, wheel side) and speeds ω_w [rad/s].
        self.angle = np.zeros(3)
        self.omega = np.zeros(3)
        #: Last measured wheel angles, unwrapped [rad] (odometry integrates their increments).
        self.angle_meas = np.zeros(3)

        self._dt = 0.0
        self._F = np.eye(2)
        self._Q = np.zeros((2, 2))
        self._B = [np.zeros((2, 3)) for _ in range(3)]
        self._u = np.zeros(3)
        self._z2 = np.zeros(2)
        self._z1 = np.zeros(1)
        self._H2 = np.eye(2)
        self._H1 = np.array([[1.0, 0.0]])
        self._R2 = np.diag([self.angle_sigma**2, self.speed_sigma**2])
        self._R1 = np.array([[self.angle_sigma**2]])
        self._kf: list[KalmanFilter] = []
        for i in range(3):
            kf = KalmanFilter(dim_x=2, dim_z=2, dim_u=3)
            kf.x = np.zeros(2)  # 1-D state: z, u and B·u stay 1-D, no (2,1)+(2,) broadcasting
            kf.F = self._F
            kf.Q = self._Q
            kf.B = self._B[i]
            kf.H = self._H2
            kf.R = self._R2
            self._kf.append(kf)
        self._set_dt(1e-3)

    @property
    def filters(self) -> tuple[KalmanFilter, KalmanFilter, KalmanFilter]:
        """The three filterpy filters (read their ``x``, ``P``, ``K``, ``y``; do not rebind F, B, Q)."""
        return self._kf[0], self._kf[1], self._kf[2]

    def _set_dt(self, dt: float) -> None:
        """Rebuild F, B, Q in place for the period dt [s] (the filters hold references to them)."""
        self._dt = dt
        self._F[0, 1] = dt
        q = self.accel_psd
        self._Q[0, 0] = q * dt**3 / 3.0
        self._Q[0, 1] = self._Q[1, 0] = q * dt**2 / 2.0
        self._Q[1, 1] = q * dt
        h = 0.5 * dt * dt
        for i in range(3):
            B, m = self._B[i], self.Mw_r[i]
            np.multiply(m, h, out=B[0])
            np.multiply(m, dt, out=B[1])

    def start(self, wheel_angle: FloatSeq, omega0: FloatSeq, wheel_speed: FloatSeq | None = None) -> None:
        """Initialise the filters at the first reading.

        Parameters
        ----------
        wheel_angle : sequence of 3 float
            First angle reading [rad, wheel side] (wrapped or not, as configured); it becomes φ(0).
        omega0 : sequence of 3 float
            Prior wheel speeds [rad/s], e.g. (1/r) P(θ0) x2_0.
        wheel_speed : sequence of 3 float, optional
            First speed reading [rad/s]; fused with ``omega0`` when given.
        """
        for i in range(3):
            kf = self._kf[i]
            phi = float(wheel_angle[i])
            kf.x = np.array([phi, float(omega0[i])])
            kf.P = np.diag([self.angle_sigma**2, self.init_speed_sigma**2])
            if wheel_speed is not None:
                self._z2[0] = phi
                self._z2[1] = wheel_speed[i]
                kf.update(self._z2, self._R2, self._H2)
            self.angle_meas[i] = phi
            self.angle[i] = kf.x[0]
            self.omega[i] = kf.x[1]

    def update(
        self,
        dt: float,
        wheel_angle: FloatSeq,
        wheel_speed: FloatSeq | None,
        tau: FloatSeq,
        fresh: Sequence[bool] | np.ndarray | None = None,
    ) -> None:
        """Predict over dt with the held torques, then correct with the readings.

        Parameters
        ----------
        dt : float
            Time since the previous update [s]; ≤ 0 skips the prediction (a repeated reading).
        wheel_angle : sequence of 3 float
            Angle readings [rad, wheel side], continuous or wrapped as configured.
        wheel_speed : sequence of 3 float or None
            Speed readings [rad/s, wheel side], or None for an angle-only update.
        tau : sequence of 3 float
            Wheel torques [N·m] commanded over the last dt (the command sent after the previous update).
        fresh : sequence of 3 bool, optional
            Which wheels have a new reading; a stale wheel is only predicted, and its predicted angle stands in
            for the measured one in :attr:`angle_meas`. Default: all fresh.
        """
        u = self._u
        u[0] = tau[0]
        u[1] = tau[1]
        u[2] = tau[2]
        predict = dt > 0.0
        if predict and abs(dt - self._dt) > self.dt_rtol * self._dt:
            self._set_dt(dt)
        period = self.angle_period
        for i in range(3):
            kf = self._kf[i]
            if predict:
                kf.predict(u=u)
            if fresh is not None and not fresh[i]:
                x = kf.x
                self.angle_meas[i] = self.angle[i] = x[0]
                self.omega[i] = x[1]
                continue
            phi = float(wheel_angle[i])
            if period > 0.0:
                phi += period * math.floor((kf.x[0] - phi) / period + 0.5)
            self.angle_meas[i] = phi
            if wheel_speed is None:
                self._z1[0] = phi
                kf.update(self._z1, self._R1, self._H1)
            else:
                self._z2[0] = phi
                self._z2[1] = wheel_speed[i]
                kf.update(self._z2, self._R2, self._H2)
            x = kf.x
            self.angle[i] = x[0]
            self.omega[i] = x[1]


class OmniOdometry:
    """Pose and velocity from the wheels: the exact inverse of eq. 2.

    P(θ)⁻¹ = (PᵀP)⁻¹ Pᵀ = diag(2/3, 2/3, 1/(3L²)) P(θ)ᵀ, so

        q̇ = r P(θ)⁻¹ ω_w,        Δq = r P(θ_mid)⁻¹ Δφ,   θ_mid = θ + Δθ/2,   Δθ = r/(3L) Σ Δφ_i

    (the third row does not depend on θ, so Δθ and θ_mid are exact). The pose integrates measured angle
    increments: speed noise never enters it, and quantisation errors do not accumulate along a straight line.
    θ is not wrapped.

    Parameters
    ----------
    params : RobotParams
        Nominal parameters (r, L).
    """

    def __init__(self, params: RobotParams) -> None:
        self.r = params.r
        self.L = params.L
        #: Pose x1 = [x, y, θ] [m, m, rad] and velocity x2 = [vx, vy, ω] [m/s, m/s, rad/s] (world frame).
        self.x1 = np.zeros(3)
        self.x2 = np.zeros(3)
        self._phi_prev = np.zeros(3)
        self._P = np.zeros((3, 3))

    def reset(self, x1_0: FloatSeq, wheel_angle: FloatSeq) -> None:
        """Start from pose ``x1_0`` with the wheels at ``wheel_angle`` [rad, unwrapped]; velocity zero."""
        for i in range(3):
            self.x1[i] = x1_0[i]
            self._phi_prev[i] = wheel_angle[i]
            self.x2[i] = 0.0

    def update(self, wheel_angle: FloatSeq, wheel_speed: FloatSeq) -> None:
        """Advance the pose by the angle increments since the last call, and set the velocity.

        Parameters
        ----------
        wheel_angle : sequence of 3 float
            Measured wheel angles [rad], unwrapped.
        wheel_speed : sequence of 3 float
            Wheel speeds ω_w [rad/s] (filtered).
        """
        r, L, P, x1, prev = self.r, self.L, self._P, self.x1, self._phi_prev
        d0 = wheel_angle[0] - prev[0]
        d1 = wheel_angle[1] - prev[1]
        d2 = wheel_angle[2] - prev[2]
        prev[0] = wheel_angle[0]
        prev[1] = wheel_angle[1]
        prev[2] = wheel_angle[2]
        dtheta = r / (3.0 * L) * (d0 + d1 + d2)
        wheel_matrix(x1[2] + 0.5 * dtheta, L, out=P)
        k = 2.0 * r / 3.0
        x1[0] += k * (P[0, 0] * d0 + P[1, 0] * d1 + P[2, 0] * d2)
        x1[1] += k * (P[0, 1] * d0 + P[1, 1] * d1 + P[2, 1] * d2)
        x1[2] += dtheta
        self.velocity(x1[2], wheel_speed, out=self.x2)

    def velocity(self, theta: float, wheel_speed: FloatSeq, out: np.ndarray) -> np.ndarray:
        """q̇ = r P(θ)⁻¹ ω_w = r diag(2/3, 2/3, 1/(3L²)) P(θ)ᵀ ω_w, written into ``out``."""
        P, r, L = self._P, self.r, self.L
        w0, w1, w2 = wheel_speed[0], wheel_speed[1], wheel_speed[2]
        wheel_matrix(theta, L, out=P)
        k = 2.0 * r / 3.0
        out[0] = k * (P[0, 0] * w0 + P[1, 0] * w1 + P[2, 0] * w2)
        out[1] = k * (P[0, 1] * w0 + P[1, 1] * w1 + P[2, 1] * w2)
        out[2] = r / (3.0 * L) * (w0 + w1 + w2)
        return out


class StateEstimator:
    """The estimator the loop uses: wheel Kalman filters, then odometry.

    Parameters
    ----------
    params : RobotParams
        Nominal robot parameters.
    wheels : WheelStateEstimator, optional
        A configured wheel estimator (encoder, gear ratio, noise); default ``WheelStateEstimator(params)``.

    Attributes
    ----------
    x1 : ndarray, shape (3,)
        Estimated pose [x, y, θ] [m, m, rad], updated in place.
    x2 : ndarray, shape (3,)
        Estimated velocity [vx, vy, ω] [m/s, m/s, rad/s], updated in place.
    wheels : WheelStateEstimator
    odometry : OmniOdometry
    """

    def __init__(self, params: RobotParams, wheels: WheelStateEstimator | None = None) -> None:
        self.params = params
        self.wheels = WheelStateEstimator(params) if wheels is None else wheels
        self.odometry = OmniOdometry(params)
        self.x1 = self.odometry.x1
        self.x2 = self.odometry.x2
        self._x1_0 = np.zeros(3)
        self._omega0 = np.zeros(3)
        self._t_prev = 0.0
        self._started = False

    def reset(self, x1_0: FloatSeq, x2_0: FloatSeq) -> None:
        """Set the initial pose and velocity; the next :meth:`update` takes the first reading.

        Parameters
        ----------
        x1_0 : sequence of 3 float
            Initial pose [x, y, θ] [m, m, rad].
        x2_0 : sequence of 3 float
            Initial velocity [vx, vy, ω] [m/s, m/s, rad/s]; becomes the wheel-speed prior (1/r) P(θ0) x2_0.
        """
        p = self.params
        P = wheel_matrix(float(x1_0[2]), p.L)
        self._omega0[:] = P @ np.asarray(x2_0, float) / p.r
        self._x1_0[:] = x1_0
        self.x1[:] = x1_0
        self.x2[:] = x2_0
        self._started = False

    def update(
        self,
        t: float,
        wheel_angle: FloatSeq,
        wheel_speed: FloatSeq | None,
        tau_cmd: FloatSeq,
        fresh: Sequence[bool] | np.ndarray | None = None,
    ) -> None:
        """Fuse one set of wheel readings taken at time t; writes ``x1`` and ``x2``.

        Parameters
        ----------
        t : float
            Time of the readings [s] (monotonic; dt = t − t_previous).
        wheel_angle : sequence of 3 float
            Wheel angles [rad, wheel side] (continuous, or wrapped per motor revolution as configured).
        wheel_speed : sequence of 3 float or None
            Wheel speeds [rad/s, wheel side], or None when the drive does not report them.
        tau_cmd : sequence of 3 float
            Wheel torques [N·m] in effect since the previous update (ignored on the first one).
        fresh : sequence of 3 bool, optional
            Which wheels' readings are new since the previous update (default all); stale wheels are predicted
            from their filter instead of re-fusing an old reading as if it were current.
        """
        wheels = self.wheels
        if not self._started:
            wheels.start(wheel_angle, self._omega0, wheel_speed)
            self.odometry.reset(self._x1_0, wheels.angle_meas)
            self.odometry.velocity(self._x1_0[2], wheels.omega, out=self.x2)
            self._t_prev = t
            self._started = True
            return
        wheels.update(t - self._t_prev, wheel_angle, wheel_speed, tau_cmd, fresh)
        self._t_prev = t
        self.odometry.update(wheels.angle_meas, wheels.omega)
