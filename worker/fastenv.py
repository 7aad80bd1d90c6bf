"""K copies of one gymnasium environment stepped in lockstep, at the simulator's speed.

The worker's cost is simulator time (paper §3.2: workers evaluate R(α) continually), so a step of
K environments should cost K simulator steps and little else. For Hopper-v5, Walker2d-v5,
HalfCheetah-v5 and Ant-v5 the K copies are K rows of MuJoCo integration state (everything
``mj_step`` reads), stepped through one MjData with ``mj_step(nstep=frame_skip)`` each: by
``mujoco.batch`` in one C call where MuJoCo has it, by a Python loop otherwise (and for Ant, whose
observation needs gymnasium's ``mj_rnePostConstraint`` after each step). One MjData for all copies
keeps the simulation's working set in the cache. The observation, reward and termination of all K
copies are computed at once with numpy from views of the rows, into preallocated buffers; the
formulas, their operation order and their dtypes are those of gymnasium's own ``step`` for those
classes, so observations and rewards are bit for bit the ones ``gym.make(env_id).step`` returns.
Resets do what gymnasium's ``reset`` does (the same seeding, the same reset noise drawn from each
copy's own ``np_random``, the same initial observation), and the time limit is gymnasium's
``TimeLimit``: ``truncated`` once ``max_episode_steps`` steps have run.
Any other environment with Box spaces is stepped through its unwrapped gymnasium env (the generic
path), with the same time limit. tests/worker/test_fastenv.py holds both paths to the plain
``gym.make`` loop, bit for bit, across terminations, truncations and resets.

A fast path is taken only for exactly those classes with rendering off; the env's own attributes
(weights, health ranges, noise scale, frame skip, model file) are read, so ``env_kwargs`` that tune
them are honoured.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import mujoco
import numpy as np
from gymnasium.wrappers import OrderEnforcing, PassiveEnvChecker, TimeLimit

__all__ = ["VecEnv", "clip_into", "make_vec_env"]

_INTEGRATION = int(mujoco.mjtState.mjSTATE_INTEGRATION)
_ALL = np.logical_and.reduce  # ndarray.all without its Python-level wrapper

# Wrappers gym.make adds that change nothing an episode returns; past them the unwrapped env is
# stepped directly (the time limit is applied here).
_INERT_WRAPPERS = (TimeLimit, OrderEnforcing, PassiveEnvChecker)


class VecEnv:
    """K copies of one env; ``step`` advances all of them with one action row each.

    Buffers (overwritten in place; read them before the next call): ``obs`` (K, obs_dim) current
    observations, ``reward`` (K,) float64, ``terminated`` and ``truncated`` (K,) bool. A copy whose
    episode ended must be ``reset`` before the next ``step``; ``elapsed`` gives each copy's steps
    since its reset.
    """

    fast: bool = False
    """True when the MuJoCo fast path steps this env."""

    def __init__(
        self, envs: list[gym.Env], max_episode_steps: int | None, num_envs: int | None = None
    ) -> None:
        env0 = envs[0]
        obs_space, act_space = env0.observation_space, env0.action_space
        if not isinstance(obs_space, gym.spaces.Box) or not isinstance(act_space, gym.spaces.Box):
            raise ValueError(
                f"only Box observation and action spaces are supported, got {obs_space} and "
                f"{act_space}"
            )
        if len(obs_space.shape) != 1 or len(act_space.shape) != 1:
            raise ValueError(
                f"observations and actions must be vectors, got shapes {obs_space.shape} and "
                f"{act_space.shape}"
            )
        if max_episode_steps is not None and max_episode_steps < 1:
            raise ValueError(f"max_episode_steps must be >= 1 or None, got {max_episode_steps}")
        self._wrapped = envs
        self.num_envs = K = len(envs) if num_envs is None else int(num_envs)
        self.obs_dim = int(obs_space.shape[0])
        self.act_dim = int(act_space.shape[0])
        self.obs_dtype = np.dtype(obs_space.dtype)
        self.act_low = np.asarray(act_space.low)
        self.act_high = np.asarray(act_space.high)
        self.max_episode_steps = max_episode_steps
        self._limit = max_episode_steps if max_episode_steps is not None else 2**62
        self.obs = np.zeros((K, self.obs_dim), self.obs_dtype)
        self.reward = np.zeros(K, np.float64)
        self.terminated = np.zeros(K, bool)
        self.truncated = np.zeros(K, bool)
        # the time limit without per-step array work: copy k started at step _t0[k] of the
        # lockstep clock _t, and no copy can hit the limit before step _next_limit
        self._t = 0
        self._t0 = np.zeros(K, np.int64)
        self._next_limit = self._limit

    @property
    def elapsed(self) -> np.ndarray:
        """(K,) steps each copy has run since its reset."""
        return self._t - self._t0

    def reset(self, k: int, seed: int | None = None) -> None:
        """Reset copy k (gymnasium's ``reset(seed=seed)``); its observation goes to ``obs[k]``."""
        self._reset(k, seed)
        self.terminated[k] = False
        self.truncated[k] = False
        # a reset only moves _next_limit later, so the old value stays a safe lower bound
        self._t0[k] = self._t

    def step(self, actions: np.ndarray) -> bool:
        """Step every copy with its row of ``actions`` (K, act_dim); True if an episode ended."""
        ended = self._step(actions)
        self._t += 1
        if self._t >= self._next_limit:
            self._next_limit = int(self._t0.min()) + self._limit
            if self._t >= self._next_limit:
                np.greater_equal(self._t - self._t0, self._limit, out=self.truncated)
                ended = True
        return ended

    def close(self) -> None:
        for env in self._wrapped:
            env.close()

    def _reset(self, k: int, seed: int | None) -> None:
        """Reset copy k's env and write its first observation into ``obs[k]``."""
        raise NotImplementedError

    def _step(self, actions: np.ndarray) -> bool:
        """Step all copies, fill obs, reward and terminated; True if any terminated."""
        raise NotImplementedError


class _GenericVecEnv(VecEnv):
    """Any Box env: one ``step`` call per copy, past gym.make's inert wrappers."""

    def __init__(self, envs: list[gym.Env], max_episode_steps: int | None) -> None:
        super().__init__(envs, max_episode_steps)
        self._envs = [_strip_inert(env) for env in envs]
        self._env_truncated = np.zeros(self.num_envs, bool)

    def _reset(self, k: int, seed: int | None) -> None:
        self._env_truncated[k] = False
        obs, _ = self._envs[k].reset(seed=seed)
        self.obs[k] = obs

    def _step(self, actions: np.ndarray) -> bool:
        for k, env in enumerate(self._envs):
            obs, reward, terminated, truncated, _ = env.step(actions[k])
            self.obs[k] = obs
            self.reward[k] = float(reward)
            self.terminated[k] = bool(terminated)
            self._env_truncated[k] = bool(truncated)
        return bool(self.terminated.any() or self._env_truncated.any())

    def step(self, actions: np.ndarray) -> bool:
        ended = super().step(actions)
        np.logical_or(self.truncated, self._env_truncated, out=self.truncated)
        return ended


def _strip_inert(env: gym.Env) -> gym.Env:
    """The env under gym.make's inert wrappers, or ``env`` itself if any other wrapper is there."""
    inner = env
    while isinstance(inner, gym.Wrapper):
        if not isinstance(inner, _INERT_WRAPPERS):
            return env
        inner = inner.env
    return inner


def _state_offset(model: mujoco.MjModel, component: mujoco.mjtState) -> int:
    """Where ``component`` starts in an mjSTATE_INTEGRATION row (components are in bit order)."""
    below = _INTEGRATION & (int(component) - 1)
    return int(mujoco.mj_stateSize(model, below))


class _Sims:
    """K simulations of one MjModel, each one row of a (K, nstate) mjSTATE_INTEGRATION array.

    The row is everything ``mj_step`` reads of an MjData (time, qpos, qvel, act, warmstart,
    controls, applied forces, ...), so stepping row k through any MjData is stepping copy k's own
    MjData, bit for bit. ``qpos``, ``qvel`` and ``ctrl`` are (K, ·) views of the rows; in a row qpos
    is followed by qvel, so ``state[:, qpos_at : qpos_at + nq + nv]`` is the state vector.
    """

    def __init__(self, model: mujoco.MjModel, num: int) -> None:
        self.model = model
        self.state = self._make_state(num, int(mujoco.mj_stateSize(model, _INTEGRATION)))
        self.qpos_at = _state_offset(model, mujoco.mjtState.mjSTATE_QPOS)
        nq, nv, nu = int(model.nq), int(model.nv), int(model.nu)
        if _state_offset(model, mujoco.mjtState.mjSTATE_QVEL) != self.qpos_at + nq:
            raise RuntimeError("this MuJoCo's state rows do not hold qvel right after qpos")
        ctrl_at = _state_offset(model, mujoco.mjtState.mjSTATE_CTRL)
        self.qpos = self.state[:, self.qpos_at : self.qpos_at + nq]
        self.qvel = self.state[:, self.qpos_at + nq : self.qpos_at + nq + nv]
        self.ctrl = self.state[:, ctrl_at : ctrl_at + nu]

    def _make_state(self, num: int, nstate: int) -> np.ndarray:
        return np.zeros((num, nstate), np.float64)

    def step(self, nstep: int) -> None:
        raise NotImplementedError


class _BatchSims(_Sims):
    """MuJoCo's own batch (``mujoco.batch.Batch``, one thread): one C call steps all K rows.

    Each row is loaded into one shared MjData, stepped and saved back, so the simulation's working
    set stays hot in the cache however many copies there are, and no Python runs per copy.
    """

    def __init__(self, model: mujoco.MjModel, num: int) -> None:
        from mujoco.batch import Batch

        self._batch = Batch(model, nsim=num, nthread=1)
        super().__init__(model, num)

    def _make_state(self, num: int, nstate: int) -> np.ndarray:
        state = self._batch.state
        if state.shape != (num, nstate) or state.dtype != np.float64:
            raise RuntimeError(f"mujoco.batch gave {state.dtype} {state.shape} state rows")
        return state

    def step(self, nstep: int) -> None:
        self._batch.step(nstep=nstep)


class _SwapSims(_Sims):
    """The same in Python: one MjData, each row set into it, stepped and read back in turn.

    Also runs ``mj_rnePostConstraint`` after each copy's step when ``rne`` (gymnasium does, and Ant
    reads the contact forces it computes), and copies the MjData fields ``outputs`` names into
    (K, size) buffers (``out[name]``) after each copy's step.
    """

    def __init__(
        self, model: mujoco.MjModel, num: int, *, rne: bool = False, outputs: tuple[str, ...] = ()
    ) -> None:
        super().__init__(model, num)
        self.data = mujoco.MjData(model)
        self._rne = rne
        self._rows = list(self.state)  # row views, so the loop indexes nothing
        self.out: dict[str, np.ndarray] = {}
        # per copy: (destination row memoryview, source memoryview) pairs; a buffer copy between
        # memoryviews costs a fraction of a numpy assignment
        self._copies: list[list[tuple[memoryview, memoryview]]] = [[] for _ in range(num)]
        for name in outputs:
            src = getattr(self.data, name).reshape(-1)  # a view: MjData's memory never moves
            buf = np.zeros((num, src.size), np.float64)
            self.out[name] = buf
            for k in range(num):
                self._copies[k].append((memoryview(buf[k]), memoryview(src)))

    def step(self, nstep: int) -> None:
        m, d, spec = self.model, self.data, _INTEGRATION
        set_state, get_state, step = mujoco.mj_setState, mujoco.mj_getState, mujoco.mj_step
        rne = mujoco.mj_rnePostConstraint if self._rne else None
        for row, copies in zip(self._rows, self._copies, strict=True):
            set_state(m, d, row, spec)
            step(m, d, nstep)
            if rne is not None:
                rne(m, d)
            get_state(m, d, row, spec)
            for dst, src in copies:
                dst[:] = src

    def kinematics(self, k: int) -> None:
        """Positions of copy k's bodies (``mj_kinematics``) into ``out``, as after a reset."""
        mujoco.mj_setState(self.model, self.data, self._rows[k], _INTEGRATION)
        mujoco.mj_kinematics(self.model, self.data)
        for dst, src in self._copies[k]:
            dst[:] = src


class _MujocoVecEnv(VecEnv):
    """Common part of the MuJoCo fast paths.

    The K copies are K rows of integration state (:class:`_Sims`), stepped with one MjModel: per
    step the actions are written into the rows' controls and every row gets
    ``mj_step(nstep=frame_skip)`` (through ``mujoco.batch`` when MuJoCo has it, else
    :class:`_SwapSims`). The observation, reward and health of all copies are then computed at
    once from (K, ·) views of the rows. Only one gymnasium env is made: its attributes give the
    model and the env's parameters, and each copy has its own ``np_random``, seeded as
    ``Env.reset(seed=...)`` seeds it.
    """

    fast = True
    backend = "batch"

    def __init__(
        self, env: gym.Env, num_envs: int, max_episode_steps: int | None, backend: str | None
    ) -> None:
        super().__init__([env], max_episode_steps, num_envs)
        u = env.unwrapped
        self._u = u
        m = self._model = u.model
        self._frame_skip = int(u.frame_skip)
        self._dt = u.dt
        self._nq, self._nv = int(m.nq), int(m.nv)
        K = self.num_envs
        self._sims = self._make_sims(m, K, backend)
        self.backend = "batch" if isinstance(self._sims, _BatchSims) else "swap"
        self._rngs: list[np.random.Generator | None] = [None] * K
        s = self._sims.state
        q0 = self._qpos_at = self._sims.qpos_at
        self._qvel_at, self._qvel_end = q0 + self._nq, q0 + self._nq + self._nv
        self._state_vec = s[:, q0 : self._qvel_end]  # qpos, qvel
        self._x = self._x_view()
        self._x_prev = np.zeros(K, np.float64)
        self._ctrl_cost = np.zeros(K, np.float32)
        self._ctrl_sq = np.zeros((K, self.act_dim), np.float32)
        self._tmp = np.zeros(K, np.float64)
        self._healthy = np.ones(K, bool)
        self._term_unhealthy = False
        self._init_qpos = u.init_qpos.copy()
        self._init_qvel = u.init_qvel.copy()
        self._noise_scale = float(u._reset_noise_scale)
        # the integration state mj_resetData leaves (time 0, zero controls, forces, warmstart)
        fresh = mujoco.MjData(m)
        mujoco.mj_resetData(m, fresh)
        self._reset_state = np.zeros(s.shape[1], np.float64)
        mujoco.mj_getState(m, fresh, self._reset_state, _INTEGRATION)
        s[:] = self._reset_state

    def _make_sims(self, model: mujoco.MjModel, num: int, backend: str | None) -> _Sims:
        if backend == "swap":
            return _SwapSims(model, num)
        try:
            return _BatchSims(model, num)
        except (ImportError, TypeError, AttributeError, RuntimeError):
            if backend == "batch":
                raise
            # no mujoco.batch, or one unlike the one this was written for: the Python loop is
            # exact too
            return _SwapSims(model, num)

    def _x_view(self) -> np.ndarray:
        """(K,) the x coordinate the forward reward differentiates: qpos[0] (Ant: the torso's)."""
        return self._sims.qpos[:, 0]

    def _reset(self, k: int, seed: int | None) -> None:
        # MujocoEnv.reset, step by step: seed np_random; mj_resetData; reset_model: qpos and
        # qvel noise (drawn in that order from np_random), set_state (qpos, qvel, mj_forward),
        # _get_obs. The integration state mj_resetData leaves is copied into the row instead:
        # it is all mj_step reads. mj_forward only computes derived quantities, which nothing
        # reads before the next mj_step recomputes them (Ant: the torso position, see there).
        if seed is not None or self._rngs[k] is None:
            self._rngs[k] = gym.utils.seeding.np_random(seed)[0]
        rng, scale = self._rngs[k], self._noise_scale
        sims = self._sims
        row = sims.state[k]
        row[:] = self._reset_state
        np.add(
            self._init_qpos,
            rng.uniform(low=-scale, high=scale, size=self._nq),
            out=row[self._qpos_at : self._qvel_at],
        )
        np.add(
            self._init_qvel, self._qvel_noise(rng, scale), out=row[self._qvel_at : self._qvel_end]
        )
        self._write_obs(slice(k, k + 1))

    def close(self) -> None:
        super().close()
        self._sims = None  # type: ignore[assignment]

    def _qvel_noise(self, rng: np.random.Generator, scale: float) -> np.ndarray:
        """reset_model's qvel noise: uniform in ±scale (HalfCheetah and Ant: scale · N(0, 1))."""
        return rng.uniform(low=-scale, high=scale, size=self._nv)

    def _write_obs(self, rows: slice) -> None:
        """The observation of copies ``rows`` from their state rows, into ``obs``."""
        raise NotImplementedError

    def _step_sims(self, actions: np.ndarray) -> None:
        # data.ctrl[:] = action converts float32 to float64 the same way; gymnasium also calls
        # mj_rnePostConstraint after mj_step, which only fills cacc/cfrc_int/cfrc_ext: Hopper,
        # Walker2d and HalfCheetah never read them (nor does the next mj_step)
        np.copyto(self._sims.ctrl, actions)
        self._sims.step(self._frame_skip)

    def _forward_velocity(self) -> np.ndarray:
        """reward = (x_after - x_before) / dt, scaled by the forward weight, into ``reward``."""
        r = self.reward
        np.subtract(self._x, self._x_prev, out=r)
        np.divide(r, self._dt, out=r)
        _scale(r, self._fw)
        return r

    def _terminate(self) -> bool:
        """terminated = not healthy (if the env terminates when unhealthy); True if any is.

        Copies are reset after their episode ends, so terminated is all False until then.
        """
        if not self._term_unhealthy or _ALL(self._healthy):
            return False
        np.logical_not(self._healthy, out=self.terminated)
        return True

    def _control_cost(self, actions: np.ndarray, weight: float) -> np.ndarray:
        # gymnasium: weight * np.sum(np.square(action)), computed in the action's dtype
        if actions.dtype != self._ctrl_sq.dtype:
            self._ctrl_sq = np.zeros(actions.shape, actions.dtype)
            self._ctrl_cost = np.zeros(actions.shape[0], actions.dtype)
        c, sq = self._ctrl_cost, self._ctrl_sq
        np.square(actions, out=sq)
        np.add.reduce(sq, axis=1, out=c)  # np.sum without its Python wrapper
        np.multiply(c, weight, out=c)
        return c


class _PlanarVecEnv(_MujocoVecEnv):
    """Hopper-v5, Walker2d-v5: forward velocity + healthy bonus − control cost; unhealthy ends."""

    def __init__(self, *args: Any) -> None:
        super().__init__(*args)
        u = self._u
        nq, nv = self._nq, self._nv
        self._fw = float(u._forward_reward_weight)
        self._cw = float(u._ctrl_cost_weight)
        self._hr = float(u._healthy_reward)
        self._term_unhealthy = bool(u._terminate_when_unhealthy)
        p0 = 1 if u._exclude_current_positions_from_observation else 0
        # [qpos[p0:], qvel]: the observation before qvel is clipped to ±10, which is done with
        # per-column bounds (±inf on positions: max(x, -inf) == x for every x, NaN too)
        self._s = self._state_vec[:, p0:]
        n_pos = nq - p0
        self._obs_lo = np.array([-np.inf] * n_pos + [-10.0] * nv)
        self._obs_hi = np.array([np.inf] * n_pos + [10.0] * nv)
        # health as strict bounds on z, angle (and for Hopper every state entry from qpos[2]
        # on, qvel unclipped); a column with two ranges takes the tighter bound of each side
        # (a < x and b < x  <=>  max(a, b) < x, NaN failing both)
        min_z, max_z = u._healthy_z_range
        min_a, max_a = u._healthy_angle_range
        lo = [float(min_z), float(min_a)]
        hi = [float(max_z), float(max_a)]
        if hasattr(u, "_healthy_state_range"):
            min_s, max_s = u._healthy_state_range
            lo[1], hi[1] = max(lo[1], float(min_s)), min(hi[1], float(max_s))
            lo += [float(min_s)] * (nq + nv - 3)
            hi += [float(max_s)] * (nq + nv - 3)
        self._health = self._state_vec[:, 1 : 1 + len(lo)]  # from qpos[1] (z)
        self._h_lo = np.array(lo, np.float64)
        self._h_hi = np.array(hi, np.float64)
        # lo < x and x < hi side by side, so that one reduce over a row is np.all of both
        n = len(lo)
        self._b = np.zeros((self.num_envs, 2 * n), bool)
        self._b1, self._b2 = self._b[:, :n], self._b[:, n:]

    def _step(self, actions: np.ndarray) -> bool:
        np.copyto(self._x_prev, self._x)
        self._step_sims(actions)
        self._write_obs(slice(None))
        # health
        cols = self._health
        np.less(self._h_lo, cols, out=self._b1)
        np.less(cols, self._h_hi, out=self._b2)
        np.logical_and.reduce(self._b, axis=1, out=self._healthy)  # np.all
        # reward = (fw * ((x_after - x_before) / dt) + healthy * hr) - cw * sum(a^2)
        r = self._forward_velocity()
        _add_bonus(r, self._healthy, self._hr, self._tmp)
        np.subtract(r, self._control_cost(actions, self._cw), out=r)
        return self._terminate()

    def _write_obs(self, rows: slice) -> None:
        # qpos[p0:], clip(qvel, -10, 10)
        obs = self.obs[rows]
        clip_into(self._s[rows], self._obs_lo, self._obs_hi, out=obs)


class _HopperVecEnv(_PlanarVecEnv):
    pass


class _Walker2dVecEnv(_PlanarVecEnv):
    pass


class _HalfCheetahVecEnv(_MujocoVecEnv):
    """HalfCheetah-v5: forward velocity − control cost; never terminates."""

    def __init__(self, *args: Any) -> None:
        super().__init__(*args)
        u = self._u
        self._fw = float(u._forward_reward_weight)
        self._cw = float(u._ctrl_cost_weight)
        p0 = 1 if u._exclude_current_positions_from_observation else 0
        self._s = self._state_vec[:, p0:]  # the observation [qpos[p0:], qvel]

    def _step(self, actions: np.ndarray) -> bool:
        np.copyto(self._x_prev, self._x)
        self._step_sims(actions)
        np.copyto(self.obs, self._s, casting="same_kind")
        # reward = fw * ((x_after - x_before) / dt) - cw * sum(a^2)
        r = self._forward_velocity()
        np.subtract(r, self._control_cost(actions, self._cw), out=r)
        return False  # never terminates

    def _write_obs(self, rows: slice) -> None:
        np.copyto(self.obs[rows], self._s[rows], casting="same_kind")

    def _qvel_noise(self, rng: np.random.Generator, scale: float) -> np.ndarray:
        return scale * rng.standard_normal(self._nv)


class _AntVecEnv(_MujocoVecEnv):
    """Ant-v5: main-body forward velocity + healthy bonus − control and contact costs.

    Its observation and reward read the contact forces ``cfrc_ext`` that gymnasium's
    ``mj_rnePostConstraint`` computes after each step, and the torso's ``xpos`` before and after
    it; ``mujoco.batch`` does not run that function, so Ant is stepped by :class:`_SwapSims`.
    """

    backend = "swap"

    def __init__(self, *args: Any) -> None:
        u = args[0].unwrapped
        self._body = u.data.body(u._main_body).id
        super().__init__(*args)
        K, nq, nv = self.num_envs, self._nq, self._nv
        self._fw = float(u._forward_reward_weight)
        self._cw = float(u._ctrl_cost_weight)
        self._ccw = float(u._contact_cost_weight)
        self._hr = float(u._healthy_reward)
        self._term_unhealthy = bool(u._terminate_when_unhealthy)
        self._min_z, self._max_z = (float(v) for v in u._healthy_z_range)
        self._cf_lo, self._cf_hi = (np.float64(v) for v in u._contact_force_range)
        self._p0 = p0 = 2 if u._exclude_current_positions_from_observation else 0
        self._with_cfrc = bool(u._include_cfrc_ext_in_observation)
        self._n_obs_state = nq - p0 + nv
        self._z = self._sims.qpos[:, 2]
        self._cfrc = self._sims.out["cfrc_ext"]  # (K, nbody × 6)
        self._cf = np.zeros_like(self._cfrc)  # contact forces, clipped (bodies 0..)
        self._finite = np.zeros((K, nq + nv), bool)
        self._b = np.zeros(K, bool)
        self._contact_cost = np.zeros(K, np.float64)

    def _make_sims(self, model: mujoco.MjModel, num: int, backend: str | None) -> _Sims:
        if backend not in (None, "swap"):
            raise ValueError(f"Ant-v5 steps with the 'swap' backend only, got {backend!r}")
        return _SwapSims(model, num, rne=True, outputs=("cfrc_ext", "xpos"))

    def _x_view(self) -> np.ndarray:
        return self._sims.out["xpos"][:, 3 * self._body]

    def _reset(self, k: int, seed: int | None) -> None:
        super()._reset(k, seed)
        # the next step's x_before is the torso's position at the reset state, which
        # set_state's mj_forward computes (mj_kinematics is the part of it that does)
        sims = self._sims
        assert isinstance(sims, _SwapSims)
        sims.kinematics(k)

    def _qvel_noise(self, rng: np.random.Generator, scale: float) -> np.ndarray:
        return scale * rng.standard_normal(self._nv)

    def _write_obs(self, rows: slice) -> None:
        # reset: qpos[p0:], qvel, then zeros for cfrc_ext[1:], which mj_resetData zeroes and
        # mj_forward does not compute
        n = self._n_obs_state
        obs = self.obs[rows]
        obs[:, :n] = self._state_vec[rows, self._p0 :]
        if self._with_cfrc:
            obs[:, n:] = min(max(0.0, self._cf_lo), self._cf_hi)  # clip(0.0, lo, hi)

    def _step(self, actions: np.ndarray) -> bool:
        np.copyto(self._x_prev, self._x)
        self._step_sims(actions)
        # contact forces = clip(cfrc_ext, lo, hi)
        cf, n = self._cf, self._n_obs_state
        clip_into(self._cfrc, self._cf_lo, self._cf_hi, out=cf)
        # observation: qpos[p0:], qvel, contact forces of bodies 1..
        obs = self.obs
        obs[:, :n] = self._state_vec[:, self._p0 :]
        if self._with_cfrc:
            obs[:, n:] = cf[:, 6:]
        # health: the state vector all finite and min_z <= z <= max_z
        np.isfinite(self._state_vec, out=self._finite)
        np.logical_and.reduce(self._finite, axis=1, out=self._healthy)  # np.all
        z = self._z
        np.less_equal(self._min_z, z, out=self._b)
        np.logical_and(self._healthy, self._b, out=self._healthy)
        np.less_equal(z, self._max_z, out=self._b)
        np.logical_and(self._healthy, self._b, out=self._healthy)
        # reward = (x_velocity * fw + healthy * hr) - (ctrl_cost + contact_cost)
        r = self._forward_velocity()
        _add_bonus(r, self._healthy, self._hr, self._tmp)
        cc = self._contact_cost
        np.square(cf, out=cf)  # cf is rebuilt from cfrc_ext at the next step
        np.add.reduce(cf, axis=1, out=cc)
        np.multiply(cc, self._ccw, out=cc)
        np.add(self._control_cost(actions, self._cw), cc, out=self._tmp)
        np.subtract(r, self._tmp, out=r)
        return self._terminate()


def _clip_ufunc() -> np.ufunc | None:
    core = getattr(np, "_core", None) or getattr(np, "core", None)
    clip = getattr(getattr(core, "umath", None), "clip", None)
    return clip if isinstance(clip, np.ufunc) else None


_CLIP = _clip_ufunc()


def clip_into(
    x: np.ndarray, lo: Any, hi: Any, *, out: np.ndarray, casting: str = "same_kind"
) -> None:
    """out = clip(x, lo, hi) = minimum(maximum(x, lo), hi), NaN kept: np.clip's ufunc in one call
    (np.clip's Python wrapper costs more than np.maximum and np.minimum together)."""
    if _CLIP is not None:
        _CLIP(x, lo, hi, out=out, casting=casting)
    else:
        np.copyto(out, np.minimum(np.maximum(x, lo), hi), casting=casting)


def _scale(r: np.ndarray, w: float) -> None:
    """r *= w (skipped for w = 1, where it changes no bit)."""
    if w != 1.0:
        np.multiply(r, w, out=r)


def _add_bonus(r: np.ndarray, healthy: np.ndarray, w: float, tmp: np.ndarray) -> None:
    """r += healthy * w, the healthy bonus (for w = 1 the bool itself adds 1.0 or 0.0)."""
    if w == 1.0:
        np.add(r, healthy, out=r)
    else:
        np.multiply(healthy, w, out=tmp)
        np.add(r, tmp, out=r)


def _fast_paths() -> dict[type, type[VecEnv]]:
    from gymnasium.envs.mujoco.ant_v5 import AntEnv
    from gymnasium.envs.mujoco.half_cheetah_v5 import HalfCheetahEnv
    from gymnasium.envs.mujoco.hopper_v5 import HopperEnv
    from gymnasium.envs.mujoco.walker2d_v5 import Walker2dEnv

    return {
        HopperEnv: _HopperVecEnv,
        Walker2dEnv: _Walker2dVecEnv,
        HalfCheetahEnv: _HalfCheetahVecEnv,
        AntEnv: _AntVecEnv,
    }


def make_vec_env(
    env_id: str,
    env_kwargs: dict[str, Any] | None,
    num_envs: int,
    max_episode_steps: int | None = None,
    *,
    fast: bool = True,
    backend: str | None = None,
) -> VecEnv:
    """Make ``num_envs`` copies of ``gym.make(env_id, **env_kwargs)`` stepped in lockstep.

    ``max_episode_steps`` defaults to the registered time limit (None = none). ``fast=False``
    forces the generic path (for comparisons). ``backend`` picks how the MuJoCo fast path steps
    its rows: "batch" (``mujoco.batch``), "swap" (one MjData in Python), or None for the best
    available for the env.
    """
    if num_envs < 1:
        raise ValueError(f"num_envs must be >= 1, got {num_envs}")
    if max_episode_steps is not None and max_episode_steps < 1:
        raise ValueError(f"max_episode_steps must be >= 1 or None, got {max_episode_steps}")
    if backend not in (None, "batch", "swap"):
        raise ValueError(f"backend must be 'batch', 'swap' or None, got {backend!r}")
    kwargs = dict(env_kwargs or {})
    make_kw: dict[str, Any] = {}
    if max_episode_steps is not None:
        make_kw["max_episode_steps"] = int(max_episode_steps)
    envs = [gym.make(env_id, **make_kw, **kwargs)]
    try:
        limit = envs[0].spec.max_episode_steps if envs[0].spec is not None else None
        if max_episode_steps is not None:
            limit = int(max_episode_steps)
        u = envs[0].unwrapped
        fast_cls = None
        if fast and getattr(u, "render_mode", None) is None:
            fast_cls = _fast_paths().get(type(u))
        if fast_cls is not None:
            # one env gives the model and parameters; the copies are rows of state
            return fast_cls(envs[0], num_envs, limit, backend)
        envs += [gym.make(env_id, **make_kw, **kwargs) for _ in range(num_envs - 1)]
        return _GenericVecEnv(envs, limit)
    except BaseException:
        for env in envs:
            env.close()
        raise
