"""K copies of one gymnasium environment stepped in lockstep, at the simulator's speed.

The worker's cost is simulator time (paper §3.2: workers evaluate R(α) continually), so a step of
K environments should cost K simulator steps and little else. For Hopper-v5, Walker2d-v5,
HalfCheetah-v5 and Ant-v5 the step below calls ``mujoco.mj_step(model, data, nstep=frame_skip)``
on each copy and computes the observation, reward and termination for all K copies at once with
numpy, writing into preallocated buffers; the formulas, their operation order and their dtypes are
those of gymnasium's own ``step`` for those classes, so observations and rewards are bit for bit the
ones ``gym.make(env_id).step`` returns. Resets do what gymnasium's ``reset`` does (the same seeding,
the same reset noise drawn from the env's own ``np_random``, the same initial observation), and the
time limit is gymnasium's ``TimeLimit``: ``truncated`` once ``max_episode_steps`` steps have run.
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

__all__ = ["VecEnv", "make_vec_env"]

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

    def __init__(self, envs: list[gym.Env], max_episode_steps: int | None) -> None:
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
        self.num_envs = K = len(envs)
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
        self.obs[k] = self._reset(k, seed)
        self.terminated[k] = False
        self.truncated[k] = False
        self._t0[k] = self._t
        self._next_limit = int(self._t0.min()) + self._limit

    def step(self, actions: np.ndarray) -> bool:
        """Step every copy with its row of ``actions`` (K, act_dim); True if an episode ended."""
        ended = self._step(actions)
        self._t += 1
        if self._t >= self._next_limit:
            np.greater_equal(self._t - self._t0, self._limit, out=self.truncated)
            ended = True
        return ended

    def close(self) -> None:
        for env in self._wrapped:
            env.close()

    def _reset(self, k: int, seed: int | None) -> np.ndarray:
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

    def _reset(self, k: int, seed: int | None) -> np.ndarray:
        self._env_truncated[k] = False
        obs, _ = self._envs[k].reset(seed=seed)
        return obs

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


class _Gather:
    """Rows of a (K, width) float64 buffer filled from each copy's views by one np.concatenate."""

    def __init__(self, views: list[list[np.ndarray]], out: np.ndarray | None = None) -> None:
        flat = [[v.reshape(-1) for v in row] for row in views]  # contiguous views, no copies
        width = sum(v.size for v in flat[0])
        self.rows = np.zeros((len(views), width), np.float64) if out is None else out
        if self.rows.shape != (len(views), width) or not self.rows.flags.c_contiguous:
            raise ValueError("gather buffer must be C-contiguous (K, width)")
        self._flat = self.rows.reshape(-1)
        self._per_copy = flat
        self._all = [v for row in flat for v in row]

    def all(self) -> None:
        np.concatenate(self._all, out=self._flat)

    def one(self, k: int) -> None:
        np.concatenate(self._per_copy[k], out=self.rows[k])


class _MujocoVecEnv(VecEnv):
    """Common part of the MuJoCo fast paths.

    Per copy and step: the control and one ``mj_step(nstep=frame_skip)`` call (plus, for Ant,
    ``mj_rnePostConstraint``). Then a few ``np.concatenate`` calls (:class:`_Gather`) copy the
    fields the env reads from every copy into contiguous (K, ·) buffers, laid out so that the
    observation, reward and health are computed for all copies at once on contiguous arrays.
    """

    fast = True

    def __init__(self, envs: list[gym.Env], max_episode_steps: int | None) -> None:
        super().__init__(envs, max_episode_steps)
        self._envs = [env.unwrapped for env in envs]
        u = self._envs[0]
        m = u.model
        self._frame_skip = int(u.frame_skip)
        self._dt = u.dt
        self._nq, self._nv = int(m.nq), int(m.nv)
        for e in self._envs[1:]:
            if (e.model.nq, e.model.nv, e.model.nbody, e.model.nbuffer) != (
                m.nq, m.nv, m.nbody, m.nbuffer
            ):  # fmt: skip
                raise ValueError("the env copies compiled different MuJoCo models")
        # the copies compile the same model; stepping every copy with the first one keeps one
        # model, not K, in the cache
        self._model = m
        self._datas = [e.data for e in self._envs]
        # controls go in through memoryviews of each MjData's ctrl (its memory never moves): a
        # buffer copy from a float64 row costs a quarter of a numpy item assignment
        K = self.num_envs
        self._act64 = np.zeros((K, int(m.nu)), np.float64)
        self._act64_rows = [memoryview(row) for row in self._act64]
        self._ctrls = [memoryview(d.ctrl) for d in self._datas]
        self._gathers: list[_Gather] = []  # filled by the subclass
        # x position of the main body, before and after the step
        self._x = self._gather([[self._x_view(d)] for d in self._datas]).rows[:, 0]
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
        self._reset_state = np.zeros(mujoco.mj_stateSize(m, _INTEGRATION), np.float64)
        mujoco.mj_getState(m, fresh, self._reset_state, _INTEGRATION)

    def _gather(self, views: list[list[np.ndarray]], out: np.ndarray | None = None) -> _Gather:
        g = _Gather(views, out)
        self._gathers.append(g)
        return g

    def _x_view(self, data: mujoco.MjData) -> np.ndarray:
        """The x coordinate the forward reward differentiates: qpos[0] (Ant: the main body's)."""
        return data.qpos[0:1]

    def _reset(self, k: int, seed: int | None) -> np.ndarray:
        # MujocoEnv.reset, step by step: seed np_random; mj_resetData; reset_model: qpos and
        # qvel noise (drawn in that order from np_random), set_state (qpos, qvel, mj_forward),
        # _get_obs. mj_resetData clears all of mjData (half a megabyte, slow once the cache is
        # cold); restoring the integration state it leaves is equivalent, as mj_forward and
        # mj_step read nothing else. The observation is computed here from the gathered state,
        # as _get_obs computes it (Ant: cfrc_ext too, which mj_resetData zeroes and mj_forward
        # does not compute).
        u, d = self._envs[k], self._datas[k]
        if seed is not None:
            gym.Env.reset(u, seed=seed)
        mujoco.mj_setState(self._model, d, self._reset_state, _INTEGRATION)
        rng, scale = u.np_random, self._noise_scale
        d.qpos[:] = self._init_qpos + rng.uniform(low=-scale, high=scale, size=self._nq)
        d.qvel[:] = self._init_qvel + self._qvel_noise(rng, scale)
        mujoco.mj_forward(self._model, d)
        for g in self._gathers:
            g.one(k)
        self._write_obs(slice(k, k + 1))
        return self.obs[k]

    def _qvel_noise(self, rng: np.random.Generator, scale: float) -> np.ndarray:
        """reset_model's qvel noise: uniform in ±scale (HalfCheetah and Ant: scale · N(0, 1))."""
        return rng.uniform(low=-scale, high=scale, size=self._nv)

    def _write_obs(self, rows: slice) -> None:
        """The observation of copies ``rows`` from their gathered fields, into ``obs``."""
        raise NotImplementedError

    def _step_sims(self, actions: np.ndarray) -> None:
        # gymnasium also calls mj_rnePostConstraint here; it only fills cacc/cfrc_int/cfrc_ext,
        # which Hopper, Walker2d and HalfCheetah never read (nor does the next mj_step)
        step, m, fs = mujoco.mj_step, self._model, self._frame_skip
        np.copyto(self._act64, actions)  # data.ctrl[:] = action converts to float64 the same way
        for ctrl, a, d in zip(self._ctrls, self._act64_rows, self._datas, strict=True):
            ctrl[:] = a
            step(m, d, fs)
        for g in self._gathers:
            g.all()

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

    def __init__(self, envs: list[gym.Env], max_episode_steps: int | None) -> None:
        super().__init__(envs, max_episode_steps)
        u = self._envs[0]
        nq, nv = self._nq, self._nv
        self._fw = float(u._forward_reward_weight)
        self._cw = float(u._ctrl_cost_weight)
        self._hr = float(u._healthy_reward)
        self._term_unhealthy = bool(u._terminate_when_unhealthy)
        p0 = 1 if u._exclude_current_positions_from_observation else 0
        # rows [qpos[p0:], qvel]: the observation before qvel is clipped to ±10, which is done
        # with per-column bounds (±inf on positions: max(x, -inf) == x for every x, NaN too)
        self._s = self._gather([[d.qpos[p0:], d.qvel] for d in self._datas]).rows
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
        z_col = 1 - p0  # qpos[1] in the gathered rows
        self._health = self._s[:, z_col : z_col + len(lo)]
        self._h_lo = np.array(lo, np.float64)
        self._h_hi = np.array(hi, np.float64)
        K = self.num_envs
        self._b1 = np.zeros((K, len(lo)), bool)
        self._b2 = np.zeros((K, len(lo)), bool)

    def _step(self, actions: np.ndarray) -> bool:
        np.copyto(self._x_prev, self._x)
        self._step_sims(actions)
        self._write_obs(slice(None))
        # health
        cols = self._health
        np.less(self._h_lo, cols, out=self._b1)
        np.less(cols, self._h_hi, out=self._b2)
        np.logical_and(self._b1, self._b2, out=self._b1)
        np.logical_and.reduce(self._b1, axis=1, out=self._healthy)  # np.all
        # reward = (fw * ((x_after - x_before) / dt) + healthy * hr) - cw * sum(a^2)
        r = self._forward_velocity()
        _add_bonus(r, self._healthy, self._hr, self._tmp)
        np.subtract(r, self._control_cost(actions, self._cw), out=r)
        return self._terminate()

    def _write_obs(self, rows: slice) -> None:
        # qpos[p0:], clip(qvel, -10, 10)
        obs = self.obs[rows]
        np.maximum(self._s[rows], self._obs_lo, out=obs)
        np.minimum(obs, self._obs_hi, out=obs)


class _HopperVecEnv(_PlanarVecEnv):
    pass


class _Walker2dVecEnv(_PlanarVecEnv):
    pass


class _HalfCheetahVecEnv(_MujocoVecEnv):
    """HalfCheetah-v5: forward velocity − control cost; never terminates."""

    def __init__(self, envs: list[gym.Env], max_episode_steps: int | None) -> None:
        super().__init__(envs, max_episode_steps)
        u = self._envs[0]
        self._fw = float(u._forward_reward_weight)
        self._cw = float(u._ctrl_cost_weight)
        p0 = 1 if u._exclude_current_positions_from_observation else 0
        # the observation [qpos[p0:], qvel] is gathered straight into obs
        self._gather([[d.qpos[p0:], d.qvel] for d in self._datas], out=self.obs)

    def _step(self, actions: np.ndarray) -> bool:
        np.copyto(self._x_prev, self._x)
        self._step_sims(actions)
        # reward = fw * ((x_after - x_before) / dt) - cw * sum(a^2)
        r = self._forward_velocity()
        np.subtract(r, self._control_cost(actions, self._cw), out=r)
        return False  # never terminates

    def _write_obs(self, rows: slice) -> None:
        pass  # gathered into obs

    def _qvel_noise(self, rng: np.random.Generator, scale: float) -> np.ndarray:
        return scale * rng.standard_normal(self._nv)


class _AntVecEnv(_MujocoVecEnv):
    """Ant-v5: main-body forward velocity + healthy bonus − control and contact costs."""

    def __init__(self, envs: list[gym.Env], max_episode_steps: int | None) -> None:
        u = envs[0].unwrapped
        self._body = u.data.body(u._main_body).id
        super().__init__(envs, max_episode_steps)
        K, nq, nv = self.num_envs, self._nq, self._nv
        self._fw = float(u._forward_reward_weight)
        self._cw = float(u._ctrl_cost_weight)
        self._ccw = float(u._contact_cost_weight)
        self._hr = float(u._healthy_reward)
        self._term_unhealthy = bool(u._terminate_when_unhealthy)
        self._min_z, self._max_z = (float(v) for v in u._healthy_z_range)
        self._cf_lo, self._cf_hi = (float(v) for v in u._contact_force_range)
        p0 = 2 if u._exclude_current_positions_from_observation else 0
        self._with_cfrc = bool(u._include_cfrc_ext_in_observation)
        # rows [qpos[p0:], qvel, qpos[:p0]]: the state vector (in another order, which its
        # finiteness does not care about) whose first columns are the observation's
        s = self._gather([[d.qpos[p0:], d.qvel, d.qpos[:p0]] for d in self._datas]).rows
        self._s = s
        self._n_obs_state = nq - p0 + nv
        self._z = s[:, 2 - p0]  # qpos[2]
        self._cfrc = self._gather([[d.cfrc_ext] for d in self._datas]).rows  # (K, nbody × 6)
        self._cf = np.zeros_like(self._cfrc)  # contact forces, clipped (bodies 0..)
        self._finite = np.zeros((K, nq + nv), bool)
        self._b = np.zeros(K, bool)
        self._contact_cost = np.zeros(K, np.float64)

    def _x_view(self, data: mujoco.MjData) -> np.ndarray:
        return data.xpos[self._body, 0:1]

    def _reset(self, k: int, seed: int | None) -> np.ndarray:
        # mj_resetData zeroes cfrc_ext, which mj_forward does not compute and the reset
        # observation reads
        self._datas[k].cfrc_ext[:] = 0.0
        return super()._reset(k, seed)

    def _qvel_noise(self, rng: np.random.Generator, scale: float) -> np.ndarray:
        return scale * rng.standard_normal(self._nv)

    def _write_obs(self, rows: slice) -> None:
        # qpos[p0:], qvel, clip(cfrc_ext[1:]) (the contact forces of bodies 1..)
        n = self._n_obs_state
        obs = self.obs[rows]
        obs[:, :n] = self._s[rows, :n]
        if self._with_cfrc:
            cf = obs[:, n:]
            np.maximum(self._cfrc[rows, 6:], self._cf_lo, out=cf)
            np.minimum(cf, self._cf_hi, out=cf)

    def _step_sims(self, actions: np.ndarray) -> None:
        step, rne = mujoco.mj_step, mujoco.mj_rnePostConstraint
        m, fs = self._model, self._frame_skip
        np.copyto(self._act64, actions)
        for ctrl, a, d in zip(self._ctrls, self._act64_rows, self._datas, strict=True):
            ctrl[:] = a
            step(m, d, fs)
            rne(m, d)
        for g in self._gathers:
            g.all()

    def _step(self, actions: np.ndarray) -> bool:
        np.copyto(self._x_prev, self._x)
        self._step_sims(actions)
        # contact forces = clip(cfrc_ext, lo, hi)
        cf, n = self._cf, self._n_obs_state
        np.maximum(self._cfrc, self._cf_lo, out=cf)
        np.minimum(cf, self._cf_hi, out=cf)
        # observation: qpos[p0:], qvel, contact forces of bodies 1.. (= _write_obs)
        obs = self.obs
        obs[:, :n] = self._s[:, :n]
        if self._with_cfrc:
            obs[:, n:] = cf[:, 6:]
        # health: the state vector all finite and min_z <= z <= max_z
        np.isfinite(self._s, out=self._finite)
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
) -> VecEnv:
    """Make ``num_envs`` copies of ``gym.make(env_id, **env_kwargs)`` stepped in lockstep.

    ``max_episode_steps`` defaults to the registered time limit (None = none). ``fast=False``
    forces the generic path (for comparisons).
    """
    if num_envs < 1:
        raise ValueError(f"num_envs must be >= 1, got {num_envs}")
    if max_episode_steps is not None and max_episode_steps < 1:
        raise ValueError(f"max_episode_steps must be >= 1 or None, got {max_episode_steps}")
    kwargs = dict(env_kwargs or {})
    make_kw: dict[str, Any] = {}
    if max_episode_steps is not None:
        make_kw["max_episode_steps"] = int(max_episode_steps)
    envs = [gym.make(env_id, **make_kw, **kwargs) for _ in range(num_envs)]
    try:
        limit = envs[0].spec.max_episode_steps if envs[0].spec is not None else None
        if max_episode_steps is not None:
            limit = int(max_episode_steps)
        cls: type[VecEnv] = _GenericVecEnv
        u = envs[0].unwrapped
        if fast and getattr(u, "render_mode", None) is None:
            cls = _fast_paths().get(type(u), _GenericVecEnv)
        return cls(envs, limit)
    except BaseException:
        for env in envs:
            env.close()
        raise
