"""The measurement gate of Algorithm 1: a sample is used only if it is plausible and consistent with the model.

Each sample ``x_k`` the supervisor receives passes these checks before anything uses it
(docs/robustness.md, R1):

1. **finite** -- every entry is a finite number;
2. **envelope** -- inside the physical envelope ``|q_i| <= q_max[i]``, ``|dq_i| <= dq_max[i]``
   (:class:`~rti_tube.studies.system.Envelope` of the system, or bounds given directly);
3. **consistent** -- close to the model's one-step prediction ``xhat_k`` from the last used state
   with the input actually applied since (and the disturbance estimate, when there is one).
   With ``J`` the ticks since the last accepted sample (1 in normal operation),
   component ``i`` of the innovation ``x_k - xhat_k`` must satisfy::

       |q_i - qhat_i|   <= noise_q_i  + a_i (J h)^2 / 2
       |dq_i - dqhat_i| <= noise_dq_i + a_i  J h

   ``a_i`` bounds the acceleration the model may miss (a disturbance, a parameter error) and
   ``noise`` the sensor noise: the threshold is what an unmodelled acceleration of at most ``a``
   and the noise can explain, so it scales with the system's own magnitudes and grows while
   the gate dead-reckons.

   Where the bounds of the true plant are declared (:class:`GateSettings` ``force``,
   ``measurement``, ``plant_params``: the sampled tube's
   :class:`~rti_tube.ancillary.sampled_tube.TubeBounds` and damper range), each component's
   threshold is at least the one-period worst case those bounds allow (:func:`declared_bounds`,
   derived as :func:`~rti_tube.ancillary.sampled_tube.sampled_tightening` derives ``beta_1``)::

       beta_i = mu_i + sum_j |Phi_ij| mu_j + sum_c G_ic (f_c + |dtil_c|) + sum_k Gm_ik |x_k|

   (``mu`` the measurement bound at both ends of the period, ``Phi`` the model's one-period
   transition, ``G`` the integrated response to a force on coordinate ``c`` against which the
   estimate ``dtil`` is also wrong, ``Gm`` the response to the damper range), times
   :data:`DECLARED_MARGIN`: a sample the declared bounds make possible is never rejected.

4. **the sensor's own history** -- a sample the model's prediction rejects is still used when
   the last ``reacquire`` one-period innovations of the *raw* samples (each against the model's
   prediction from the raw sample before it) are inside the one-period threshold (the sensor
   agrees with the model again: a re-acquisition), or when they changed by less than that
   threshold from period to period (a persistent, smooth model error such as a friction far
   outside the model, which a sensor fault does not produce). A burst of independent outliers
   passes neither; a step of the sensor that persists for ``reacquire + 1`` periods is taken as
   the plant's.
5. **not stale** -- a sample bit-identical to the one before, while the model predicts that the
   state moved by more than the noise bound over the period, is a sensor that stopped updating
   (``STALE``).

A rejected sample is replaced by the prediction ``xhat_k`` (dead reckoning); the caller does not
update its disturbance observer from it. A sample the model's prediction admits deviates from it
by at most the threshold, so it moves the input by at most the law's (or the plan's) gain times
the threshold. A re-acquisition (a sample admitted by test 4 after a rejection) can move the
state further: :attr:`MeasurementGate.reacquired` says so, and the supervisor limits the input
of the ticks that follow (:mod:`rti_tube.control.recovery`).

Prediction: ``substeps`` classical Runge-Kutta steps per period of the nominal model with the
held input (as many as the model's fastest open-loop mode needs), in preallocated buffers (a
small dense solve per stage: ``n`` is small).

:class:`MeasurementGate`, the tests above on one sample, is here; its settings and verdict
(:class:`GateSettings`, :class:`GateStatus`) are :mod:`rti_tube.control.gate_settings`, the
derivation of its bounds (:func:`default_gate_bounds`, :func:`default_substeps`,
:func:`declared_bounds`) :mod:`rti_tube.control.gate_bounds`, and its compiled kernels
:mod:`rti_tube.control.gate_kernels`; all are importable from here as before.
"""

from __future__ import annotations

import numpy as np

from .._typing import ArrayLike, FloatArray
from .._vector import all_finite, max_abs, same_values
from ..errors import SettingsError, UsageError
from ..models.base import MechanicalModel
from .gate_bounds import DECLARED_MARGIN, DeclaredBounds, declared_bounds, default_gate_bounds, default_substeps
from .gate_kernels import (_diff_ratio, _inside, _model_point_into, _moved, _ratio_to, _rk4_combine, _rk4_stage_into,
                           _state_rate_into, _sub_into, _thresholds_into)
from .gate_settings import GateSettings, GateStatus

# the settings and the verdict (gate_settings), the bounds' derivation (gate_bounds) and the vector helpers
# (rti_tube._vector) are importable from here as before
__all__ = ["GateSettings", "GateStatus", "MeasurementGate", "DeclaredBounds", "declared_bounds", "default_gate_bounds",
           "default_substeps", "all_finite", "max_abs", "DECLARED_MARGIN"]


class MeasurementGate:
    """Plausibility and consistency check of each sample (module docstring), allocation-free per tick.

    Parameters
    ----------
    model : MechanicalModel
        The nominal model (its residual and mass-matrix kernels predict the next state).
    settings : GateSettings
    h : float
        Sampling period [s].
    accel_bound : array_like, shape (n,)
        Used when ``settings.accel_bound`` is None.
    noise : array_like, shape (2n,)
        Used when ``settings.noise`` is None.
    substeps : int
        Used when ``settings.substeps`` is None (:func:`default_substeps`).
    x_nominal, u_nominal : array_like, optional
        The nominal motion (shapes ``(K, 2n)`` and ``(K', m)``) the declared bounds are linearized
        along (:func:`declared_bounds`); needed when ``settings`` declares ``force``,
        ``measurement`` or ``plant_params``.
    """

    def __setstate__(self, state: dict[str, object]) -> None:
        """Unpickling (and ``copy.deepcopy``): the read-only view of the look-ahead prediction is a view again
        (pickle stores a view as an array of its own)."""
        self.__dict__.update(state)
        self._ahead_x_view = self._ahead_x.view()
        self._ahead_x_view.setflags(write=False)

    def __init__(self, model: MechanicalModel, settings: GateSettings, h: float, *, accel_bound: ArrayLike,
                 noise: ArrayLike, substeps: int = 1, x_nominal: ArrayLike | None = None,
                 u_nominal: ArrayLike | None = None) -> None:
        if not isinstance(settings, GateSettings):
            raise SettingsError(f"`gate` must be a GateSettings, got {type(settings).__name__}.")
        n = model.n
        self.model = model
        self.settings = settings
        self.h = float(h)
        self.n = n
        for name in ("q_max", "dq_max"):
            k = len(getattr(settings, name))
            if k not in (0, 1, n):
                raise SettingsError(f"`{name}` has {k} bounds for a system with n = {n} coordinates (give 1 or {n}).")
        self.q_max = np.full(n, np.inf) if not settings.q_max else np.broadcast_to(
            np.asarray(settings.q_max, dtype=np.float64), (n,)).copy()
        self.dq_max = np.full(n, np.inf) if not settings.dq_max else np.broadcast_to(
            np.asarray(settings.dq_max, dtype=np.float64), (n,)).copy()
        #: Runge-Kutta steps per period of the prediction
        self.substeps = int(settings.substeps if settings.substeps is not None else substeps)
        self.accel = self._resolve(settings.accel_bound, accel_bound, n, "accel_bound")
        self.noise = self._resolve(settings.noise, noise, 2 * n, "noise")
        #: the one-period bound of the declared force, measurement and damper bounds (None: none declared)
        self.declared: DeclaredBounds | None = None
        if settings.force is not None or settings.measurement is not None or settings.plant_params:
            if x_nominal is None or u_nominal is None:
                raise SettingsError("declared gate bounds (force, measurement, plant_params) need the nominal motion "
                                    "(x_nominal, u_nominal) to be linearized along.")
            try:
                plants = [model.with_params(**dict(ps)) for ps in settings.plant_params]  # type: ignore[attr-defined]
            except (AttributeError, KeyError, TypeError, ValueError) as exc:
                raise SettingsError(f"`plant_params` of the gate: {exc}") from None
            self.declared = declared_bounds(model, self.h, x_nominal, u_nominal, force=settings.force,
                                            measurement=settings.measurement, plants=plants)
        d = self.declared
        self._decl = d is not None
        self._meas1 = d.meas1 if d is not None else np.zeros(2 * n)
        self._Gf = np.ascontiguousarray(d.G_force) if d is not None else np.zeros((2 * n, n))
        self._Gm = np.ascontiguousarray(d.G_mismatch) if d is not None else np.zeros((2 * n, 2 * n))
        self._force = d.force if d is not None else np.zeros(n)
        #: a repeated sample is stale when the prediction moved beyond this (the noise or the declared measurement bound)
        meas = np.asarray(settings.measurement, dtype=np.float64) if settings.measurement is not None else np.zeros(2 * n)
        self._stale_noise = np.maximum(self.noise, meas)
        # the raw samples' one-period innovations and their thresholds, for the history test (4)
        R = settings.reacquire
        self._he = np.zeros((R + 1, 2 * n))
        self._hthr = np.ones((R + 1, 2 * n))
        self._saved_he = np.zeros((R + 1, 2 * n))
        self._saved_hthr = np.ones((R + 1, 2 * n))
        self._hn = 0          # consecutive valid innovations held (at most R + 1)
        self._hi = 0          # slot of the newest
        self._raw_used = False   # the previous raw sample is the last used state (it was accepted)
        # a run of bit-identical samples (test 5): its length, the model run from its first sample, stale or not
        self._rep_n = 0
        self._rep_stale = False
        self._rep_x = np.zeros(2 * n)
        self._rep_tmp = np.zeros(2 * n)
        self._thr1 = np.zeros(2 * n)
        lay = model.layout
        # slot offsets of the model's node point (one fused pack per model evaluation, _model_point_into)
        self._pt = (int(lay.q.start), int(lay.dq.start), int(lay.ddq.start), int(lay.u.start), int(lay.dtil.start),
                    int(lay.t))
        self._no_d = np.zeros(n)   # the estimate when there is none
        self._no_e = np.zeros(2 * n)
        self._z = np.zeros(lay.size)
        self._bias = np.zeros(n)
        self._mass = np.zeros(n * n)
        self._work = np.zeros(n * n + n)
        self._acc = np.zeros(n)
        self._k = np.zeros((4, 2 * n))
        self._xs = np.zeros(2 * n)
        self._thr = np.zeros(2 * n)
        self._err = np.zeros(2 * n)
        #: the state to use for the last sample checked: the sample, or the prediction
        self.x = np.zeros(2 * n)
        #: the model's prediction for the last sample checked
        self.x_pred = np.zeros(2 * n)
        self._last = np.zeros(2 * n)
        self._saved_last = np.zeros(2 * n)
        self._raw = np.zeros(2 * n)
        self._saved_raw = np.zeros(2 * n)
        self._xr = np.zeros(2 * n)
        self._raw_ok = False
        self._first = True
        self._saved: tuple = (True, 0, 0, 0.0, 0, 0, 0, False, False, 0, 0, False, False, 0.0, 0, 0, 0, False)
        self._saved_rep = np.zeros(2 * n)
        # the prediction of the next sample made ahead of it (predict_ahead): its inputs and result
        self._ahead = False
        self._ahead_ok = False
        self._ahead_x = np.zeros(2 * n)
        self._ahead_x_view = self._ahead_x.view()
        self._ahead_x_view.setflags(write=False)
        self._ahead_u = np.zeros(model.m)
        self._ahead_d = np.zeros(n)
        self._ahead_has_d = False
        self._ahead_t = 0.0
        #: checks whose prediction was made ahead of the sample (:meth:`predict_ahead`)
        self.predicted_ahead = 0
        #: innovation ratio of the last sample (max over components of ``|x - xhat|`` / threshold; > 1 rejects)
        self.ratio = 0.0
        #: ticks since the last accepted sample
        self.since = 0
        #: consecutive rejections
        self.streak = 0
        #: rejections since construction, and times the sensor was declared lost
        self.rejections = 0
        self.lost_events = 0
        self.status = GateStatus.ACCEPTED
        #: the last sample was admitted by the sensor's history (test 4) against the model's prediction
        self.by_history = False
        #: the last sample ended a rejection streak and its state lies beyond the one-period threshold of the
        #: dead-reckoned prediction (the used state jumped: the supervisor limits the next inputs)
        self.reacquired = False
        #: ratio of the last accepted sample to the one-period threshold about the prediction (the jump)
        self.jump = 0.0
        #: samples admitted by the sensor's history, and re-acquisitions, since construction
        self.history_accepts = 0
        self.reacquisitions = 0

    @staticmethod
    def _resolve(given: float | tuple[float, ...] | None, default: ArrayLike, size: int, name: str) -> FloatArray:
        if isinstance(given, (int, float)):
            given = (float(given),)
        if given is None:
            v = np.asarray(default, dtype=np.float64).reshape(-1)
            if v.shape[0] == 1:
                v = np.full(size, float(v[0]))
        elif len(given) == 1:
            v = np.full(size, given[0])
        else:
            v = np.asarray(given, dtype=np.float64)
        if v.shape != (size,) or not np.all(np.isfinite(v)) or np.any(v <= 0.0):
            raise SettingsError(f"`{name}` must be one bound or {size} bounds > 0, got {given if given is not None else default!r}.")
        return v

    # ------------------------------------------------------------------ state
    @property
    def lost(self) -> bool:
        """Whether more than ``max_rejections`` consecutive samples were rejected."""
        return self.streak > self.settings.max_rejections

    def reset(self, x0: FloatArray) -> None:
        """Forget the past; the finite ``x0`` stands in for a first sample that is rejected."""
        np.copyto(self._last, x0)
        np.copyto(self.x, x0)
        np.copyto(self.x_pred, x0)
        self._first = True
        self._raw_ok = False
        self._raw_used = False
        self._hn = 0
        self._rep_n = 0
        self._rep_stale = False
        self.since = 0
        self.streak = 0
        self.ratio = 0.0
        self.status = GateStatus.ACCEPTED
        self.by_history = False
        self.reacquired = False
        self.jump = 0.0
        self._ahead = False

    def save(self) -> None:
        """Remember the state (for :meth:`restore`: a tick that fails leaves the gate as it was)."""
        np.copyto(self._saved_last, self._last)
        np.copyto(self._saved_raw, self._raw)
        np.copyto(self._saved_he, self._he)
        np.copyto(self._saved_hthr, self._hthr)
        self._saved = (self._first, self.since, self.streak, self.ratio, int(self.status), self.rejections,
                       self.lost_events, self._raw_ok, self._raw_used, self._hn, self._hi, self.by_history,
                       self.reacquired, self.jump, self.history_accepts, self.reacquisitions, self._rep_n,
                       self._rep_stale)
        np.copyto(self._saved_rep, self._rep_x)

    def restore(self) -> None:
        """Go back to the state of the last :meth:`save`."""
        np.copyto(self._last, self._saved_last)
        np.copyto(self._raw, self._saved_raw)
        np.copyto(self._he, self._saved_he)
        np.copyto(self._hthr, self._saved_hthr)
        (f, self.since, self.streak, self.ratio, status, self.rejections, self.lost_events, raw_ok, raw_used, self._hn,
         self._hi, self.by_history, self.reacquired, self.jump, self.history_accepts, self.reacquisitions, self._rep_n,
         self._rep_stale) = self._saved
        np.copyto(self._rep_x, self._saved_rep)
        self._first = bool(f)
        self._raw_ok = bool(raw_ok)
        self._raw_used = bool(raw_used)
        self.status = GateStatus(status)
        self._ahead = False

    @property
    def last(self) -> FloatArray:
        """The last state used (the sample, or the prediction that replaced it), read-only."""
        v = self._last.view()
        v.setflags(write=False)
        return v

    def inside_envelope(self, x: FloatArray) -> bool:
        """Whether ``x`` is finite and (with the gate enabled) inside the envelope; allocation-free."""
        xv = np.asarray(x, dtype=np.float64)
        if xv.shape != (2 * self.n,):
            return False
        return bool(_inside(xv, self.q_max, self.dq_max, self.n, self.settings.enabled))

    # ------------------------------------------------------------- prediction
    def _deriv(self, x: FloatArray, u: FloatArray, dtil: FloatArray | None, t: float, out: FloatArray) -> bool:
        n = self.n
        z = self._z
        q0, dq0, ddq0, u0, d0, it = self._pt
        _model_point_into(z, x, n, q0, dq0, ddq0, u0, u, d0, self._no_d if dtil is None else dtil, it, float(t))
        k = self.model.kernels
        th = self.model.theta
        k.res.value_into(z, th, self._bias)
        k.mass.value_into(z, th, self._mass)
        return bool(_state_rate_into(self._mass, self._bias, n, self._work, self._acc, x, out))

    def predict_into(self, x0: FloatArray, u: FloatArray, dtil: FloatArray | None, t0: float, T: float,
                     out: FloatArray) -> bool:
        """``out`` = the nominal model from ``x0`` at ``t0`` over ``T`` [s] with ``u`` held (RK4). False if it failed.

        Raises
        ------
        UsageError
            ``u`` is not an input of length ``m`` or ``dtil`` not an estimate of length ``n`` (the
            compiled point packing does not check).
        """
        u = np.asarray(u, dtype=np.float64)
        if u.shape != (self.model.m,):
            raise UsageError(f"`u` must be an input of length {self.model.m}, got shape {u.shape}.")
        if dtil is not None:
            dtil = np.asarray(dtil, dtype=np.float64)
            if dtil.shape != (self.n,):
                raise UsageError(f"`dtil` must be an estimate of length {self.n}, got shape {dtil.shape}.")
        steps = self.substeps * max(1, int(round(T / self.h)))
        dt = T / steps
        k = self._k
        xs = self._xs
        np.copyto(out, x0)
        t = t0
        for _ in range(steps):
            ok = self._deriv(out, u, dtil, t, k[0])
            _rk4_stage_into(xs, out, k[0], 0.5 * dt)
            ok = self._deriv(xs, u, dtil, t + 0.5 * dt, k[1]) and ok
            _rk4_stage_into(xs, out, k[1], 0.5 * dt)
            ok = self._deriv(xs, u, dtil, t + 0.5 * dt, k[2]) and ok
            _rk4_stage_into(xs, out, k[2], dt)
            ok = self._deriv(xs, u, dtil, t + dt, k[3]) and ok
            if not ok:
                return False
            _rk4_combine(k, dt / 6.0, out)
            t += dt
        return all_finite(out)

    def predict_ahead(self, u: FloatArray, dtil: FloatArray | None, t: float) -> None:
        """Predict the next sample (one period from the last state, ``u`` held from ``t``) before it arrives.

        The prediction :meth:`check` makes for a sample one period after the last one depends only
        on the last state and the input since; made ahead (after the input is out), it is reused by
        the next :meth:`check` with the same ``u``, ``dtil`` and ``t`` and ``J = 1``, so the check at
        the sample only compares. Any other check predicts as usual.
        """
        self._ahead = False
        if self._first:
            return
        self._ahead_ok = self.predict_into(self._last, u, dtil, t, self.h, self._ahead_x) and \
            self.inside_envelope(self._ahead_x)
        np.copyto(self._ahead_u, u)
        self._ahead_has_d = dtil is not None
        if dtil is not None:
            np.copyto(self._ahead_d, dtil)
        self._ahead_t = float(t)
        self._ahead = True

    @property
    def prediction(self) -> FloatArray | None:
        """The prediction of the next sample made by :meth:`predict_ahead` (read-only view); ``None``
        when there is none (before the first sample, or a prediction outside the envelope)."""
        return self._ahead_x_view if (self._ahead and self._ahead_ok) else None

    def _ahead_matches(self, u: FloatArray, dtil: FloatArray | None, t: float, J: int) -> bool:
        if not (self._ahead and J == 1 and t == self._ahead_t and (dtil is not None) == self._ahead_has_d):
            return False
        if not same_values(np.asarray(u, dtype=np.float64), self._ahead_u):
            return False
        return dtil is None or bool(same_values(np.asarray(dtil, dtype=np.float64), self._ahead_d))

    # ------------------------------------------------------------------ check
    def thresholds_into(self, T: float, x_from: FloatArray, x_to: FloatArray, dtil: FloatArray | None,
                        out: FloatArray) -> FloatArray:
        """The consistency threshold of each component after ``T`` seconds of prediction from ``x_from``
        to ``x_to`` (module docstring, 3), into ``out`` (allocation-free)."""
        has_d = dtil is not None
        _thresholds_into(out, self.accel, self.noise, float(T), self.h, self.n, self._decl, self._meas1, self._Gf,
                         self._force, dtil if has_d else self._no_d, has_d, self._Gm, x_from, x_to, DECLARED_MARGIN)
        return out

    def _ratio(self, x: FloatArray, ref: FloatArray, T: float, x_from: FloatArray | None = None,
               dtil: FloatArray | None = None) -> float:
        """``max_i |x_i - ref_i| / threshold_i(T)``, the threshold after ``T`` seconds of prediction from
        ``x_from`` (default the last used state) to ``ref``."""
        self.thresholds_into(T, self._last if x_from is None else x_from, ref, dtil, self._thr)
        return float(_ratio_to(x, ref, self._thr))

    def _record_innovation(self, x: FloatArray, xr: FloatArray, x_from: FloatArray, dtil: FloatArray | None) -> None:
        """Push the raw innovation ``x - xr`` (one period from the raw sample ``x_from``) and its threshold."""
        R1 = self._he.shape[0]
        self._hi = (self._hi + 1) % R1
        _sub_into(self._he[self._hi], x, xr)
        self.thresholds_into(self.h, x_from, xr, dtil, self._hthr[self._hi])
        self._hn = min(self._hn + 1, R1)

    def _history_admits(self) -> bool:
        """Test 4 of the module docstring on the innovations held: the last ``R`` inside their thresholds
        (the sensor agrees with the model again), or changed by less than the threshold over each of the
        last ``R`` periods (a smooth model error)."""
        R = self.settings.reacquire
        R1 = R + 1
        if self._hn < R:
            return False
        inside = True
        for j in range(R):
            s = (self._hi - j) % R1
            if not _ratio_to(self._he[s], self._no_e, self._hthr[s]) <= 1.0:
                inside = False
                break
        if inside:
            return True
        if self._hn < R1:
            return False
        for j in range(R):
            s = (self._hi - j) % R1
            if not _diff_ratio(self._he[s], self._he[(s - 1) % R1], self._hthr[s]) <= 1.0:
                return False
        return True

    def _repeat(self, x: FloatArray, xr: FloatArray | None, u_prev: FloatArray, dtil: FloatArray | None,
                t_prev: float) -> bool:
        """Test 5 of the module docstring: ``x`` repeats the previous raw sample bit for bit while the model,
        run from the first of the repeated samples with the inputs applied since, moved beyond the noise
        bound. Once stale, a run of repeats stays stale until the sample changes."""
        if xr is None or not same_values(x, self._raw):
            self._rep_n = 0
            self._rep_stale = False
            return False
        if self._rep_n == 0:
            np.copyto(self._rep_x, xr)       # one period of the model from the first repeated sample
        elif not self._rep_stale:
            if not self.predict_into(self._rep_x, u_prev, dtil, t_prev, self.h, self._rep_tmp):
                return False
            np.copyto(self._rep_x, self._rep_tmp)
        self._rep_n += 1
        if not self._rep_stale and _moved(self._rep_x, self._raw, self._stale_noise):
            self._rep_stale = True
        return self._rep_stale

    def check(self, x: FloatArray, u_prev: FloatArray, dtil: FloatArray | None, t_prev: float, J: int) -> GateStatus:
        """Check the sample ``x`` taken ``J`` periods after the last one; :attr:`x` is then the state to use.

        ``u_prev``: the input the plant received since; ``dtil``: the disturbance estimate (or
        None); ``t_prev``: the time of the last sample [s]. The first sample after :meth:`reset`
        is checked for finiteness and the envelope only (there is no prediction yet); if it fails,
        the state given to :meth:`reset` is used.
        """
        st = self.settings
        J = max(int(J), 1)
        first = self._first
        if first:
            np.copyto(self.x_pred, self._last)
        elif self._ahead_matches(u_prev, dtil, t_prev, J):
            np.copyto(self.x_pred, self._ahead_x if self._ahead_ok else self._last)
            self.predicted_ahead += 1
        elif not (self.predict_into(self._last, u_prev, dtil, t_prev, J * self.h, self.x_pred)
                  and self.inside_envelope(self.x_pred)):
            np.copyto(self.x_pred, self._last)   # a prediction that fails or leaves the envelope holds the last state
        self._ahead = False
        status = GateStatus.ACCEPTED
        self.ratio = 0.0
        self.by_history = False
        self.reacquired = False
        since0 = self.since
        finite = all_finite(x)
        inside = finite and self.inside_envelope(x)
        checks = st.enabled and st.consistency and not first
        # the model's one-period prediction from the previous raw sample (tests 4 and 5): when that
        # sample was used, it is x_pred; after a rejection it is predicted here
        xr: FloatArray | None = None
        if inside and checks and J == 1 and self._raw_ok:
            if self._raw_used:
                xr = self.x_pred
            elif self.predict_into(self._raw, u_prev, dtil, t_prev, self.h, self._xr) and self.inside_envelope(self._xr):
                xr = self._xr
        if not finite:
            status = GateStatus.NONFINITE
        elif not inside:
            status = GateStatus.OUTSIDE_ENVELOPE
        elif checks and st.stale and self._repeat(x, xr, u_prev, dtil, t_prev):
            status = GateStatus.STALE
        elif checks:
            if xr is not None:
                self._record_innovation(x, xr, self._raw, dtil)
            else:
                self._hn = 0
            self.ratio = self._ratio(x, self.x_pred, (self.since + J) * self.h, dtil=dtil)
            if not self.ratio <= 1.0:
                status = GateStatus.INCONSISTENT
            elif self.since > 0 and not self._ratio(x, self.x_pred, J * self.h, dtil=dtil) <= 1.0:
                # re-acquisition after a rejection: a sample that only the grown (dead-reckoning)
                # threshold admits must also agree with the sample before it (the sensor agrees with
                # itself over one period), so that a burst of outliers is not let in one by one
                ok = xr is not None and self._ratio(x, xr, self.h, x_from=self._raw, dtil=dtil) <= 1.0
                if not ok:
                    status = GateStatus.INCONSISTENT
            if status is GateStatus.INCONSISTENT and self._history_admits():
                status = GateStatus.ACCEPTED
                self.by_history = True
                self.history_accepts += 1
        if status is not GateStatus.STALE and not (inside and checks and xr is not None):
            self._hn = 0           # the chain of raw innovations is broken (a gap, a bad sample, a stale one)
        if status is GateStatus.STALE:
            self._hn = 0
        # the raw sample, for the tests 4 and 5 of the next one
        self._raw_ok = inside
        if inside:
            np.copyto(self._raw, x)
        self._raw_used = status is GateStatus.ACCEPTED
        if status is GateStatus.ACCEPTED:
            if since0 > 0 and checks:
                # how far the used state jumps from the dead-reckoned prediction, in one-period thresholds
                self.jump = self._ratio(x, self.x_pred, J * self.h, dtil=dtil)
                self.reacquired = self.jump > 1.0
                if self.reacquired:
                    self.reacquisitions += 1
            else:
                self.jump = 0.0
            np.copyto(self.x, x)
            self.since = 0
            self.streak = 0
        else:
            np.copyto(self.x, self.x_pred)
            self.since += J
            self.streak += 1
            self.rejections += 1
            if self.streak == st.max_rejections + 1:
                self.lost_events += 1
        np.copyto(self._last, self.x)
        self._first = False
        self.status = status
        return status
