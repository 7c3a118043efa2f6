"""State estimation from the wheel encoders: a Kalman filter per wheel, then odometry.

Data flow, one update per received feedback set (SYSTEM.md, the loop):

* :class:`WheelStateEstimator` — one Kalman filter per wheel, state [φ, ω] (wheel angle, unwrapped [rad];
  wheel speed [rad/s]). Input: the three commanded wheel torques τ, through the θ-independent wheel-space
  input matrix (1/r) M_w, M_w = P(θ) G(θ) (CONTROL.md §1, eq. 2, 6). Measurement: the encoder angle
  (wrapped or not) and, where the drive reports one, the speed. The filter is filterpy's
  :class:`~filterpy.kalman.KalmanFilter` — the same F, B, Q, H, R and the same equations (predict
  x = Fx + Bu, P = FPFᵀ + Q; update with the Joseph form P = (I−KH)P(I−KH)ᵀ + KRKᵀ) — written out for 2×2
  matrices on plain floats: no arrays are allocated per update (filterpy rebinds x, P, K, S, y… on every
  call, ≈ 60 µs for three wheels here against ≈ 10 µs). :class:`FilterpyWheelEstimator` is the same
  estimator on filterpy's objects: the reference, held to this one within 1e-12 by the tests.
* :class:`OmniOdometry` — eq. 2 inverted: q̇ = r P(θ)⁻¹ ω_w, and the pose from the measured encoder-angle
  increments, Δq = r P(θ_mid)⁻¹ Δφ.
* :class:`StateEstimator` — the façade the loop uses: ``reset(x1_0, x2_0)``, then
  ``update(t, wheel_angle, wheel_speed, tau_cmd)`` writing into the preallocated ``x1`` = [x, y, θ] and
  ``x2`` = [vx, vy, ω].

Everything is allocated at construction; ``update`` allocates nothing when its inputs are Python lists (or
``array.array``), as the loop passes them (numpy inputs work too: reading their elements creates numpy
scalars).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from firmware_py import kernels
from firmware_py.model import _CA1, _CA2, _SA1, _SA2, RobotParams, input_matrix, wheel_matrix

TWO_PI = 2.0 * math.pi

if kernels.c is not None:  # the odometry of the compiled update: the wheel angles' cos and sin, these very floats
    kernels.c.set_wheel_angles(_CA1, _SA1, _CA2, _SA2)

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


def realtime_angle_sigma(params: RobotParams, kc2: Sequence[float], resolution_sigma: float,
                         timing_sigma_s: float) -> float:
    """The std of a wheel-angle reading in a realtime loop: quantisation and timing, √(σ_q² + (ω_max σ_t)²).

    A reading's angle is carried to the loop's time by its measured age, so an error σ_t in the age is an angle
    error ω σ_t; ω_max is the largest wheel speed within the velocity bounds kc2 (eq. 2:
    |ω_w| ≤ (√(vx² + vy²) + L |ω|) / r). Modelling it keeps the filter from reading a timing error as a speed
    (with the quantisation σ alone, ≈ 1e-5 rad for a DJI M3508, a 1 ms slip at 2.5 rad/s looks like 2.5 rad/s).

    Parameters
    ----------
    params : RobotParams
        Nominal r, L.
    kc2 : sequence of 3 float
        Velocity bounds [m/s, m/s, rad/s].
    resolution_sigma : float
        Quantisation σ of the angle [rad, wheel side].
    timing_sigma_s : float
        σ of a reading's time as the loop knows it [s].
    """
    w_max = (math.hypot(kc2[0], kc2[1]) + params.L * abs(kc2[2])) / params.r
    return math.sqrt(resolution_sigma**2 + (w_max * timing_sigma_s) ** 2)


def quantisation_sigma(encoder_cpr: int, gear_ratio: float) -> float:
    """σ of one count, (2π / (encoder_cpr · gear_ratio)) / √12 [rad, wheel side]."""
    return TWO_PI / (encoder_cpr * gear_ratio) / math.sqrt(12.0)


def _floor(x: float) -> float:
    """⌊x⌋ as a float (exact for |x| < 2⁵²; no int object, unlike math.floor)."""
    return x - x % 1.0


class _WheelFilterModel:
    """What both wheel estimators share: the filter's matrices, from the nominal model and the noise figures.

    Per wheel i, between two updates dt apart, with the torques held (zero-order hold):

        φ⁺ = φ + dt ω + ½ dt² a_i,    ω⁺ = ω + dt a_i,    a_i = (1/r) Σ_j M_w[i, j] τ_j

    i.e. F = [[1, dt], [0, 1]], B = [½ dt², dt]ᵀ (1/r) M_w[i, :], u = τ. Everything else that accelerates
    the wheel (viscous friction, the ω-coupling of eq. 6, Ṗ q̇, disturbances, parameter error) is modelled
    as white acceleration noise of spectral density ``accel_psd``: Q = q [[dt³/3, dt²/2], [dt²/2, dt]].
    Measurement: H = I, R = diag(σ_φ², σ_ω²) (angle and speed), or H = [1, 0], R = [σ_φ²] (angle only).
    F, B and Q are rebuilt only when dt moves by more than ``dt_rtol`` (the rule both estimators follow, so
    that they use the same matrices).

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
        q = quantisation_sigma(encoder_cpr, self.gear_ratio)
        self.angle_sigma = q if angle_sigma is None else float(angle_sigma)
        self.speed_sigma = float(speed_sigma)
        self.accel_psd = float(accel_psd)
        self.init_speed_sigma = float(init_speed_sigma)
        self.dt_rtol = float(dt_rtol)
        #: (1/r) M_w: wheel acceleration [rad/s²] per N·m of each torque, from the nominal parameters.
        self.Mw_r = wheel_input_matrix(params) / params.r
        #: R = diag(σ_φ², σ_ω²)
        self.r_angle = self.angle_sigma**2
        self.r_speed = self.speed_sigma**2
        self._dt = 0.0

    def _needs_rebuild(self, dt: float) -> bool:
        return abs(dt - self._dt) > self.dt_rtol * self._dt


class WheelStateEstimator(_WheelFilterModel):
    """Three per-wheel Kalman filters, state [φ, ω], input τ, measurement angle (+ speed), on plain floats.

    filterpy's :class:`~filterpy.kalman.KalmanFilter` equations with the matrices of the base class (see
    there and :class:`FilterpyWheelEstimator`), unrolled for 2×2: ``update`` allocates nothing. The
    covariance is propagated through every update, a missing reading included (predict only), so P grows
    across a feedback gap exactly as filterpy's does.

    Two exact shortcuts, neither of which changes a single bit of the result:

    * **One covariance for three wheels.** P, K and the Joseph update depend only on dt, on which wheels have a
      reading and on R — not on the readings or the torques. The three wheels start with the same P; while every
      update treats them alike (all three fresh, or all three stale) their covariances stay bitwise equal, so
      P and K are computed once and each wheel applies K to its own innovation. When one wheel misses a frame
      the filters fall back to a covariance per wheel, and share again as soon as the three are bitwise equal
      (the fixed point of the Riccati recursion after the gap).
    * **Steady state.** Once an update gives the shared P of two updates before to the last bit (the discrete
      Riccati recursion's fixed point for this dt, R and H — in floating point often a cycle of two neighbouring
      values rather than one), the following updates with the same F, Q, H, R and every wheel fresh repeat that
      cycle: its two P and K are reused without recomputing. A rebuild of F, B, Q (dt moved
      by more than ``dt_rtol``), an update without prediction (dt ≤ 0), a stale wheel or a change of H (angle
      only ↔ angle and speed) ends the shortcut, and the full recursion runs.

    Parameters
    ----------
    compiled : bool
        Run the shared update in the compiled kernel when it was built (default); False: always the Python.
    Other parameters: see :class:`_WheelFilterModel`.

    Attributes
    ----------
    angle_l, omega_l, angle_meas_l : list of float
        Posterior angle and speed, last measured (unwrapped) angle, per wheel (written in place; what the
        odometry and the loop read: no numpy scalars). ``angle``, ``omega``, ``angle_meas`` are the same as
        arrays (read-outs that allocate).
    steady_updates, shared_updates, updates, rebuilds : float
        How many updates reused the steady-state P and K, how many computed one P for the three wheels, all of
        them, and how many rebuilt F, B, Q for a new dt (floats: an int counter above 256 would be a new object
        per update).
    """

    def __init__(self, params: RobotParams, compiled: bool = True, **kw: float | int | bool | None) -> None:
        super().__init__(params, **kw)  # type: ignore[arg-type]
        #: the shared update in the compiled kernel (firmware_py/kernels.py), when built and ``compiled``: the
        #: expressions of :meth:`_update_shared` in the same order, the same bits (tests/test_kernels.py)
        self._kf3 = kernels.c.kf3_shared if compiled and kernels.c is not None else None
        # F = [[1, dt], [0, 1]], Q = [[q00, q01], [q01, q11]], B_i = [h·Mw_r[i, :], dt·Mw_r[i, :]]
        self._F01 = 0.0
        self._q00 = self._q01 = self._q11 = 0.0
        self._mw = [[float(v) for v in row] for row in self.Mw_r]
        self._b0 = [[0.0] * 3 for _ in range(3)]  # row 0 of B_i (angle)
        self._b1 = [[0.0] * 3 for _ in range(3)]  # row 1 of B_i (speed)
        # per wheel: x = [φ, ω], P = [[p00, p01], [p10, p11]] (when not shared), and the last prior
        self._x0 = [0.0] * 3
        self._x1 = [0.0] * 3
        self._p00 = [0.0] * 3
        self._p01 = [0.0] * 3
        self._p10 = [0.0] * 3
        self._p11 = [0.0] * 3
        self._prior0 = [0.0] * 3
        self._prior1 = [0.0] * 3
        # the shared covariance (valid while _shared); _ss: the shared updates repeat a cycle of the last two (1 angle
        # only, 2 angle and speed; 0 not known to)
        self._shared = False
        self._c00 = self._c01 = self._c10 = self._c11 = 0.0
        self._ss = 0
        # the last two shared updates, [p00, p01, p10, p11, k00, k01, k10, k11] each (_hi: the latest), and how many
        # consecutive ones had the same F, Q, H, R (_hn, with _hmode the H: 1 angle only, 2 angle and speed)
        self._hs = [[0.0] * 8, [0.0] * 8]
        self._hi = 0
        self._hn = 0.0
        self._hmode = 0
        self.angle_l = [0.0] * 3
        self.omega_l = [0.0] * 3
        self.angle_meas_l = [0.0] * 3
        self.steady_updates = 0.0
        self.shared_updates = 0.0
        self.updates = 0.0
        self.rebuilds = -1.0  # (the one below is not a rebuild)
        self._set_dt(1e-3)

    # ---- read-outs (allocate; not for the hot path) --------------------------------------------------

    @property
    def angle(self) -> np.ndarray:
        """Estimated wheel angles φ [rad] (unwrapped, wheel side)."""
        return np.array(self.angle_l)

    @property
    def omega(self) -> np.ndarray:
        """Estimated wheel speeds ω_w [rad/s]."""
        return np.array(self.omega_l)

    @property
    def angle_meas(self) -> np.ndarray:
        """Last measured wheel angles, unwrapped [rad] (odometry integrates their increments)."""
        return np.array(self.angle_meas_l)

    @property
    def x(self) -> np.ndarray:
        """Posterior states [[φ, ω] per wheel], shape (3, 2)."""
        return np.array([self._x0, self._x1]).T

    @property
    def P(self) -> np.ndarray:
        """Posterior covariances, shape (3, 2, 2)."""
        if self._shared:
            return np.array([[[self._c00, self._c01], [self._c10, self._c11]]] * 3)
        return np.array([[[self._p00[i], self._p01[i]], [self._p10[i], self._p11[i]]] for i in range(3)])

    @property
    def x_prior(self) -> np.ndarray:
        """States after the last prediction (before the correction), shape (3, 2)."""
        return np.array([self._prior0, self._prior1]).T

    @property
    def F(self) -> np.ndarray:
        return np.array([[1.0, self._F01], [0.0, 1.0]])

    @property
    def Q(self) -> np.ndarray:
        return np.array([[self._q00, self._q01], [self._q01, self._q11]])

    def B(self, i: int) -> np.ndarray:
        """B of wheel i, shape (2, 3)."""
        return np.array([self._b0[i], self._b1[i]])

    # ---- the filter -----------------------------------------------------------------------------------

    def _set_dt(self, dt: float) -> None:
        """F, B, Q for the period dt [s] (the expressions of FilterpyWheelEstimator._set_dt)."""
        self._dt = dt
        self._F01 = dt
        q = self.accel_psd
        self._q00 = q * dt**3 / 3.0
        self._q01 = q * dt**2 / 2.0
        self._q11 = q * dt
        self._ss = 0  # a new F, Q: a new fixed point
        self._hn = 0.0
        self.rebuilds += 1.0
        h = 0.5 * dt * dt
        i = 0
        while i < 3:  # (a realtime loop rebuilds often: no range objects, the inner loop unrolled)
            m, b0, b1 = self._mw[i], self._b0[i], self._b1[i]
            m0, m1, m2 = m[0], m[1], m[2]
            b0[0], b0[1], b0[2] = m0 * h, m1 * h, m2 * h
            b1[0], b1[1], b1[2] = m0 * dt, m1 * dt, m2 * dt
            i += 1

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
        self._shared = False
        self._ss = 0
        for i in range(3):
            phi = float(wheel_angle[i])
            self._x0[i] = phi
            self._x1[i] = float(omega0[i])
            self._p00[i] = self.angle_sigma**2
            self._p01[i] = self._p10[i] = 0.0
            self._p11[i] = self.init_speed_sigma**2
            if wheel_speed is not None:
                self._update2(i, phi, float(wheel_speed[i]))
            self._publish(i, phi)
        self._try_share()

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
            Which wheels have a new reading; a stale wheel is only predicted (its covariance grows), and its
            predicted angle stands in for the measured one in :attr:`angle_meas_l`. Default: all fresh.
        """
        self.updates += 1.0
        predict = dt > 0.0
        if predict and abs(dt - self._dt) > self.dt_rtol * self._dt:
            self._set_dt(dt)
        u0 = float(tau[0])
        u1 = float(tau[1])
        u2 = float(tau[2])
        if fresh is None:
            all_fresh, none_fresh = True, False
        else:
            all_fresh = bool(fresh[0] and fresh[1] and fresh[2])
            none_fresh = not (fresh[0] or fresh[1] or fresh[2])
        if self._shared and (all_fresh or none_fresh):
            self._update_shared(predict, all_fresh, wheel_angle, wheel_speed, u0, u1, u2)
            return
        if self._shared:  # the wheels part: each gets its own copy of the shared covariance
            self._unshare()
        period = self.angle_period
        i = 0
        while i < 3:
            if predict:
                self._predict(i, u0, u1, u2)
            if fresh is not None and not fresh[i]:
                self._publish(i, self._x0[i])
            else:
                phi = float(wheel_angle[i])
                if period > 0.0:
                    phi += period * _floor((self._x0[i] - phi) / period + 0.5)
                if wheel_speed is None:
                    self._update1(i, phi)
                else:
                    self._update2(i, phi, float(wheel_speed[i]))
                self._publish(i, phi)
            i += 1
        self._try_share()

    def _update_shared(self, predict: bool, fresh: bool, wheel_angle: FloatSeq, wheel_speed: FloatSeq | None,
                       u0: float, u1: float, u2: float) -> None:
        """The update of the three wheels with one covariance (all fresh, or all stale): see the class."""
        kf3 = self._kf3
        if kf3 is not None:
            kf3(self, predict, fresh, wheel_angle, wheel_speed, u0, u1, u2)  # what follows, in C
            return
        dt = self._F01
        mode = 0 if not fresh else (1 if wheel_speed is None else 2)
        k00 = k01 = k10 = k11 = 0.0
        if predict and mode != 0 and self._ss == mode:
            # the cycle: this update's gain and posterior are those of two updates ago
            hi = self._hi ^ 1
            self._hi = hi
            h = self._hs[hi]
            self._c00, self._c01, self._c10, self._c11 = h[0], h[1], h[2], h[3]
            k00, k01, k10, k11 = h[4], h[5], h[6], h[7]
            self.steady_updates += 1.0
        else:
            self.shared_updates += 1.0
            p00, p01, p10, p11 = self._c00, self._c01, self._c10, self._c11
            if predict:  # P = F P Fᵀ + Q (the arithmetic of _predict)
                f00 = p00 + dt * p10
                f01 = p01 + dt * p11
                p00, p01, p10, p11 = (f00 + f01 * dt) + self._q00, f01 + self._q01, \
                    (p10 + p11 * dt) + self._q01, p11 + self._q11
            if mode == 2:  # the arithmetic of _update2
                r0, r1 = self.r_angle, self.r_speed
                s00 = p00 + r0
                s11 = p11 + r1
                det = s00 * s11 - p01 * p10
                si00, si01, si10, si11 = s11 / det, -p01 / det, -p10 / det, s00 / det
                k00 = p00 * si00 + p01 * si10
                k01 = p00 * si01 + p01 * si11
                k10 = p10 * si00 + p11 * si10
                k11 = p10 * si01 + p11 * si11
                a00, a01, a10, a11 = 1.0 - k00, -k01, -k10, 1.0 - k11
                m00 = a00 * p00 + a01 * p10
                m01 = a00 * p01 + a01 * p11
                m10 = a10 * p00 + a11 * p10
                m11 = a10 * p01 + a11 * p11
                kr00, kr01, kr10, kr11 = k00 * r0, k01 * r1, k10 * r0, k11 * r1
                p00, p01, p10, p11 = (m00 * a00 + m01 * a01) + (kr00 * k00 + kr01 * k01), \
                    (m00 * a10 + m01 * a11) + (kr00 * k10 + kr01 * k11), \
                    (m10 * a00 + m11 * a01) + (kr10 * k00 + kr11 * k01), \
                    (m10 * a10 + m11 * a11) + (kr10 * k10 + kr11 * k11)
            elif mode == 1:  # the arithmetic of _update1
                r0 = self.r_angle
                si = 1.0 / (p00 + r0)
                k00, k10 = p00 * si, p10 * si
                a00, a10 = 1.0 - k00, -k10
                m00, m01 = a00 * p00, a00 * p01
                m10, m11 = a10 * p00 + p10, a10 * p01 + p11
                kr0, kr1 = k00 * r0, k10 * r0
                p00, p01, p10, p11 = m00 * a00 + kr0 * k00, (m00 * a10 + m01) + kr0 * k10, \
                    m10 * a00 + kr1 * k00, (m10 * a10 + m11) + kr1 * k10
            # P_k == P_(k-2) after two updates with the same F, Q, H, R: f(P_(k-2)) = P_(k-1), f(P_(k-1)) = P_k =
            # P_(k-2), a cycle of period 2 (or 1: a fixed point), repeated exactly from here on
            proper = predict and mode != 0
            h = self._hs[self._hi ^ 1]  # P, K of update k−2, overwritten with update k's
            if proper and mode == self._hmode and self._hn >= 1.0 and p00 == h[0] and p01 == h[1] \
                    and p10 == h[2] and p11 == h[3]:
                self._ss = mode
            else:
                self._ss = 0
            h[0], h[1], h[2], h[3], h[4], h[5], h[6], h[7] = p00, p01, p10, p11, k00, k01, k10, k11
            self._hi ^= 1
            if proper and mode == self._hmode:
                self._hn += 1.0
            else:
                self._hn = 1.0 if proper else 0.0
                self._hmode = mode if proper else 0
            self._c00, self._c01, self._c10, self._c11 = p00, p01, p10, p11
        # the states, each wheel with its own torques and innovation
        X0, X1, PR0, PR1 = self._x0, self._x1, self._prior0, self._prior1
        A, W, M = self.angle_l, self.omega_l, self.angle_meas_l
        B0, B1 = self._b0, self._b1
        period = self.angle_period
        i = 0
        while i < 3:
            x0, x1 = X0[i], X1[i]
            if predict:  # x = F x + B u
                b0, b1 = B0[i], B1[i]
                x0 = (x0 + dt * x1) + (b0[0] * u0 + b0[1] * u1 + b0[2] * u2)
                x1 = x1 + (b1[0] * u0 + b1[1] * u1 + b1[2] * u2)
                PR0[i] = x0
                PR1[i] = x1
            if mode == 0:
                phi = x0
            else:
                phi = float(wheel_angle[i])
                if period > 0.0:
                    phi += period * _floor((x0 - phi) / period + 0.5)
                y0 = phi - x0
                if mode == 2:
                    y1 = float(wheel_speed[i]) - x1  # type: ignore[index]
                    x0, x1 = x0 + (k00 * y0 + k01 * y1), x1 + (k10 * y0 + k11 * y1)
                else:
                    x0, x1 = x0 + k00 * y0, x1 + k10 * y0
            X0[i] = A[i] = x0
            X1[i] = W[i] = x1
            M[i] = phi
            i += 1

    def _unshare(self) -> None:
        """Give every wheel its own copy of the shared covariance (the wheels are about to be treated apart)."""
        for i in range(3):
            self._p00[i], self._p01[i], self._p10[i], self._p11[i] = self._c00, self._c01, self._c10, self._c11
        self._shared = False
        self._ss = 0
        self._hn = 0.0

    def _try_share(self) -> None:
        """Share one covariance again when the three wheels' are bitwise equal."""
        p00, p01, p10, p11 = self._p00, self._p01, self._p10, self._p11
        if (p00[0] == p00[1] == p00[2] and p01[0] == p01[1] == p01[2] and p10[0] == p10[1] == p10[2]
                and p11[0] == p11[1] == p11[2]):
            self._c00, self._c01, self._c10, self._c11 = p00[0], p01[0], p10[0], p11[0]
            self._shared = True
            self._ss = 0
            self._hn = 0.0

    def _predict(self, i: int, u0: float, u1: float, u2: float) -> None:
        """x = F x + B u; P = F P Fᵀ + Q (filterpy's predict, alpha = 1)."""
        dt = self._F01
        b0, b1 = self._b0[i], self._b1[i]
        x0, x1 = self._x0[i], self._x1[i]
        x0 = (x0 + dt * x1) + (b0[0] * u0 + b0[1] * u1 + b0[2] * u2)
        x1 = x1 + (b1[0] * u0 + b1[1] * u1 + b1[2] * u2)
        self._x0[i] = self._prior0[i] = x0
        self._x1[i] = self._prior1[i] = x1
        p00, p01, p10, p11 = self._p00[i], self._p01[i], self._p10[i], self._p11[i]
        # F P = [[p00 + dt p10, p01 + dt p11], [p10, p11]]; (F P) Fᵀ, then + Q
        f00 = p00 + dt * p10
        f01 = p01 + dt * p11
        self._p00[i] = (f00 + f01 * dt) + self._q00
        self._p01[i] = f01 + self._q01
        self._p10[i] = (p10 + p11 * dt) + self._q01
        self._p11[i] = p11 + self._q11

    def _update2(self, i: int, z0: float, z1: float) -> None:
        """Angle and speed: H = I, R = diag(r_φ, r_ω); K = P S⁻¹; Joseph form."""
        r0, r1 = self.r_angle, self.r_speed
        p00, p01, p10, p11 = self._p00[i], self._p01[i], self._p10[i], self._p11[i]
        s00 = p00 + r0
        s11 = p11 + r1
        det = s00 * s11 - p01 * p10
        si00, si01, si10, si11 = s11 / det, -p01 / det, -p10 / det, s00 / det
        k00 = p00 * si00 + p01 * si10
        k01 = p00 * si01 + p01 * si11
        k10 = p10 * si00 + p11 * si10
        k11 = p10 * si01 + p11 * si11
        x0, x1 = self._x0[i], self._x1[i]
        y0, y1 = z0 - x0, z1 - x1
        self._x0[i] = x0 + (k00 * y0 + k01 * y1)
        self._x1[i] = x1 + (k10 * y0 + k11 * y1)
        # P = (I − K) P (I − K)ᵀ + K R Kᵀ
        a00, a01, a10, a11 = 1.0 - k00, -k01, -k10, 1.0 - k11
        m00 = a00 * p00 + a01 * p10
        m01 = a00 * p01 + a01 * p11
        m10 = a10 * p00 + a11 * p10
        m11 = a10 * p01 + a11 * p11
        kr00, kr01, kr10, kr11 = k00 * r0, k01 * r1, k10 * r0, k11 * r1
        self._p00[i] = (m00 * a00 + m01 * a01) + (kr00 * k00 + kr01 * k01)
        self._p01[i] = (m00 * a10 + m01 * a11) + (kr00 * k10 + kr01 * k11)
        self._p10[i] = (m10 * a00 + m11 * a01) + (kr10 * k00 + kr11 * k01)
        self._p11[i] = (m10 * a10 + m11 * a11) + (kr10 * k10 + kr11 * k11)

    def _update1(self, i: int, z0: float) -> None:
        """Angle only: H = [1, 0], R = [r_φ]; K = P Hᵀ / S; Joseph form."""
        r0 = self.r_angle
        p00, p01, p10, p11 = self._p00[i], self._p01[i], self._p10[i], self._p11[i]
        si = 1.0 / (p00 + r0)
        k0, k1 = p00 * si, p10 * si
        x0 = self._x0[i]
        y = z0 - x0
        self._x0[i] = x0 + k0 * y
        self._x1[i] = self._x1[i] + k1 * y
        a00, a10 = 1.0 - k0, -k1  # I − K H = [[a00, 0], [a10, 1]]
        m00, m01 = a00 * p00, a00 * p01
        m10, m11 = a10 * p00 + p10, a10 * p01 + p11
        kr0, kr1 = k0 * r0, k1 * r0
        self._p00[i] = m00 * a00 + kr0 * k0
        self._p01[i] = (m00 * a10 + m01) + kr0 * k1
        self._p10[i] = m10 * a00 + kr1 * k0
        self._p11[i] = (m10 * a10 + m11) + kr1 * k1

    def _publish(self, i: int, phi_meas: float) -> None:
        self.angle_l[i] = self._x0[i]
        self.omega_l[i] = self._x1[i]
        self.angle_meas_l[i] = phi_meas


class FilterpyWheelEstimator(_WheelFilterModel):
    """The same three wheel filters on filterpy's :class:`~filterpy.kalman.KalmanFilter` objects: the reference.

    Same interface as :class:`WheelStateEstimator`; F, B, Q are shared buffers the filters hold, rebuilt in
    place by the same rule. filterpy allocates its x, P, K, S, y… on every predict/update, so this one is
    for tests and benchmarks, not the loop.
    """

    def __init__(self, params: RobotParams, **kw: float | int | bool | None) -> None:
        from filterpy.kalman import KalmanFilter

        super().__init__(params, **kw)  # type: ignore[arg-type]
        #: Estimated wheel angles φ [rad] (unwrapped, wheel side) and speeds ω_w [rad/s].
        self.angle = np.zeros(3)
        self.omega = np.zeros(3)
        #: Last measured wheel angles, unwrapped [rad] (odometry integrates their increments).
        self.angle_meas = np.zeros(3)
        self._F = np.eye(2)
        self._Q = np.zeros((2, 2))
        self._B = [np.zeros((2, 3)) for _ in range(3)]
        self._u = np.zeros(3)
        self._z2 = np.zeros(2)
        self._z1 = np.zeros(1)
        self._H2 = np.eye(2)
        self._H1 = np.array([[1.0, 0.0]])
        self._R2 = np.diag([self.r_angle, self.r_speed])
        self._R1 = np.array([[self.r_angle]])
        self._kf = []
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
    def filters(self) -> tuple:
        """The three filterpy filters (read their ``x``, ``P``, ``K``, ``y``; do not rebind F, B, Q)."""
        return self._kf[0], self._kf[1], self._kf[2]

    @property
    def x(self) -> np.ndarray:
        return np.array([kf.x for kf in self._kf])

    @property
    def P(self) -> np.ndarray:
        return np.array([kf.P for kf in self._kf])

    @property
    def x_prior(self) -> np.ndarray:
        return np.array([kf.x_prior for kf in self._kf])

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
    θ is not wrapped. P(θ) rows are [−sin(θ+α_i), cos(θ+α_i), L] (eq. 2), computed on floats.

    Parameters
    ----------
    params : RobotParams
        Nominal parameters (r, L).

    Attributes
    ----------
    x1, x2 : ndarray, shape (3,)
        Pose [x, y, θ] [m, m, rad] and velocity [vx, vy, ω] [m/s, m/s, rad/s] (world frame), in place.
    x1_l, x2_l : list of float
        The same as Python lists (what the loop hands to the controller and the supervisor).
    """

    def __init__(self, params: RobotParams) -> None:
        self.r = params.r
        self.L = params.L
        self.x1 = np.zeros(3)
        self.x2 = np.zeros(3)
        self.x1_l = [0.0] * 3
        self.x2_l = [0.0] * 3
        self._phi_prev = [0.0] * 3

    def reset(self, x1_0: FloatSeq, wheel_angle: FloatSeq) -> None:
        """Start from pose ``x1_0`` with the wheels at ``wheel_angle`` [rad, unwrapped]; velocity zero."""
        for i in range(3):
            self.x1[i] = self.x1_l[i] = float(x1_0[i])
            self._phi_prev[i] = float(wheel_angle[i])
            self.x2[i] = self.x2_l[i] = 0.0

    def update(self, wheel_angle: FloatSeq, wheel_speed: FloatSeq) -> None:
        """Advance the pose by the angle increments since the last call, and set the velocity.

        Parameters
        ----------
        wheel_angle : sequence of 3 float
            Measured wheel angles [rad], unwrapped.
        wheel_speed : sequence of 3 float
            Wheel speeds ω_w [rad/s] (filtered).
        """
        r, L, x1, prev = self.r, self.L, self.x1_l, self._phi_prev
        a0, a1, a2 = float(wheel_angle[0]), float(wheel_angle[1]), float(wheel_angle[2])
        d0 = a0 - prev[0]
        d1 = a1 - prev[1]
        d2 = a2 - prev[2]
        prev[0] = a0
        prev[1] = a1
        prev[2] = a2
        dtheta = r / (3.0 * L) * (d0 + d1 + d2)
        th = x1[2] + 0.5 * dtheta
        st, ct = math.sin(th), math.cos(th)
        # sin(θ+α) = sθ cα + cθ sα, cos(θ+α) = cθ cα − sθ sα (α_0 = 0)
        s1 = st * _CA1 + ct * _SA1
        c1 = ct * _CA1 - st * _SA1
        s2 = st * _CA2 + ct * _SA2
        c2 = ct * _CA2 - st * _SA2
        k = 2.0 * r / 3.0
        x = x1[0] + k * (-st * d0 - s1 * d1 - s2 * d2)
        y = x1[1] + k * (ct * d0 + c1 * d1 + c2 * d2)
        theta = x1[2] + dtheta
        x1[0] = x
        x1[1] = y
        x1[2] = theta
        out = self.x1
        out[0] = x
        out[1] = y
        out[2] = theta
        # the velocity at the new θ (the arithmetic of _velocity, inline: no call on the hot path)
        w0, w1, w2 = float(wheel_speed[0]), float(wheel_speed[1]), float(wheel_speed[2])
        st, ct = math.sin(theta), math.cos(theta)
        s1 = st * _CA1 + ct * _SA1
        c1 = ct * _CA1 - st * _SA1
        s2 = st * _CA2 + ct * _SA2
        c2 = ct * _CA2 - st * _SA2
        vx = k * (-st * w0 - s1 * w1 - s2 * w2)
        vy = k * (ct * w0 + c1 * w1 + c2 * w2)
        w = r / (3.0 * L) * (w0 + w1 + w2)
        x2, out = self.x2_l, self.x2
        x2[0] = out[0] = vx
        x2[1] = out[1] = vy
        x2[2] = out[2] = w

    def _velocity(self, theta: float, w0: float, w1: float, w2: float) -> None:
        r, L = self.r, self.L
        st, ct = math.sin(theta), math.cos(theta)
        s1 = st * _CA1 + ct * _SA1
        c1 = ct * _CA1 - st * _SA1
        s2 = st * _CA2 + ct * _SA2
        c2 = ct * _CA2 - st * _SA2
        k = 2.0 * r / 3.0
        vx = k * (-st * w0 - s1 * w1 - s2 * w2)
        vy = k * (ct * w0 + c1 * w1 + c2 * w2)
        w = r / (3.0 * L) * (w0 + w1 + w2)
        x2, out = self.x2_l, self.x2
        x2[0] = out[0] = vx
        x2[1] = out[1] = vy
        x2[2] = out[2] = w

    def velocity(self, theta: float, wheel_speed: FloatSeq, out: np.ndarray) -> np.ndarray:
        """q̇ = r P(θ)⁻¹ ω_w = r diag(2/3, 2/3, 1/(3L²)) P(θ)ᵀ ω_w, written into ``out`` (and ``x2``)."""
        self._velocity(float(theta), float(wheel_speed[0]), float(wheel_speed[1]), float(wheel_speed[2]))
        out[0], out[1], out[2] = self.x2_l
        return out


class StateEstimator:
    """The estimator the loop uses: wheel Kalman filters, then odometry.

    Parameters
    ----------
    params : RobotParams
        Nominal robot parameters.
    wheels : WheelStateEstimator or FilterpyWheelEstimator, optional
        A configured wheel estimator (encoder, gear ratio, noise); default ``WheelStateEstimator(params)``.
    use_speed : bool
        True: the drives' speed readings are fused as a measurement alongside the angles; False: the angles
        only (``estimator.use_speed``; the speeds passed to :meth:`update` are then ignored).

    Attributes
    ----------
    x1 : ndarray, shape (3,)
        Estimated pose [x, y, θ] [m, m, rad], updated in place.
    x2 : ndarray, shape (3,)
        Estimated velocity [vx, vy, ω] [m/s, m/s, rad/s], updated in place.
    x1_l, x2_l : list of float
        The same as Python lists, updated in place (read them on the hot path: no numpy scalars).
    wheels : WheelStateEstimator
    odometry : OmniOdometry
    """

    def __init__(
        self, params: RobotParams, wheels: WheelStateEstimator | FilterpyWheelEstimator | None = None,
        use_speed: bool = True,
    ) -> None:
        self.params = params
        self.wheels = WheelStateEstimator(params) if wheels is None else wheels
        #: fuse the drives' speed readings with the angles (H = I); False: angles only (H = [1, 0]), the speed
        #: readings passed to :meth:`update` are ignored (``estimator.use_speed``)
        self.use_speed = bool(use_speed)
        self.odometry = OmniOdometry(params)
        self.x1 = self.odometry.x1
        self.x2 = self.odometry.x2
        self.x1_l = self.odometry.x1_l
        self.x2_l = self.odometry.x2_l
        self._x1_0 = np.zeros(3)
        self._omega0 = np.zeros(3)
        self._t_prev = 0.0
        self._started = False
        # the wheel estimator's lists where it has them (no numpy scalars), its arrays otherwise
        w = self.wheels
        self._meas = getattr(w, "angle_meas_l", w.angle_meas)
        self._omega = getattr(w, "omega_l", w.omega)
        #: the whole update in the compiled kernel in the common case (the wheels' covariance shared, every wheel
        #: fresh or none; a new dt calls the wheels' _set_dt): :meth:`update`'s calls below in C, the same bits; the
        #: wheels' ``compiled``
        #: decides (tests/test_kernels.py)
        self._est3 = (kernels.c.Est3(self.x1, self.x2).update
                      if kernels.c is not None and getattr(w, "_kf3", None) is not None else None)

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
        for i in range(3):
            self.x1[i] = self.x1_l[i] = float(x1_0[i])
            self.x2[i] = self.x2_l[i] = float(x2_0[i])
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
            Wheel speeds [rad/s, wheel side], or None when the drive does not report them (ignored when
            ``use_speed`` is False).
        tau_cmd : sequence of 3 float
            Wheel torques [N·m] in effect since the previous update (ignored on the first one).
        fresh : sequence of 3 bool, optional
            Which wheels' readings are new since the previous update (default all); stale wheels are predicted
            from their filter instead of re-fusing an old reading as if it were current.
        """
        fast = self._est3
        if fast is not None and fast(self, t, wheel_angle, wheel_speed, tau_cmd, fresh):
            return  # (the common case, done in C)
        wheels = self.wheels
        if not self.use_speed:
            wheel_speed = None
        if not self._started:
            wheels.start(wheel_angle, self._omega0, wheel_speed)
            self.odometry.reset(self._x1_0, wheels.angle_meas)
            self.odometry.velocity(self._x1_0[2], wheels.omega, out=self.x2)
            self._t_prev = t
            self._started = True
            return
        wheels.update(t - self._t_prev, wheel_angle, wheel_speed, tau_cmd, fresh)
        self._t_prev = t
        self.odometry.update(self._meas, self._omega)
