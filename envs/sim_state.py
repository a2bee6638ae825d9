"""Exact save and restore of a Meta-World simulation, as one float64 vector.

Restoring ``qpos``/``qvel`` alone is wrong, and ``deepcopy``/pickling a Meta-World env
loses the mocap targets, the solver's warm start and the goal. What makes a replay
bit-exact is:

* MuJoCo's full integration state (``mjSTATE_INTEGRATION``: time, qpos, qvel, act,
  warm start, controls, applied forces, mocap poses, equality flags);
* Meta-World's step-time attributes: the step counter, the previous-frame half of the
  observation, the last stable observation and the simulator-exception flag;
* the layout (the "rand vec" that placed objects and goal at reset), so a state can be
  restored into any instance of the same task, not only the one that saved it.

The vector has a fixed width :data:`SIM_STATE_DIM` for every task so states of different
tasks can share one batch; a header records the task and the sizes of each part.

Layout: ``[version, task_id, path_length, sim_exception, n_rand, n_mj,
obs(39), prev_obs(18), rand_vec(n_rand), mj_state(n_mj), zero padding]``.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

__all__ = ["SIM_STATE_DIM", "SimState", "capture", "layout_bytes", "restore"]

SIM_STATE_DIM = 512
_VERSION = 1.0
_HEADER = 6
_OBS = 39
_PREV = 18
_SPEC = mujoco.mjtState.mjSTATE_INTEGRATION


@dataclass
class SimState:
    """The unpacked parts of a saved state (see the module docstring)."""

    task_id: int
    path_length: int
    sim_exception: bool
    obs: np.ndarray
    prev_obs: np.ndarray
    rand_vec: np.ndarray
    mj_state: np.ndarray

    def pack(self) -> np.ndarray:
        n_rand, n_mj = self.rand_vec.size, self.mj_state.size
        out = np.zeros(SIM_STATE_DIM, dtype=np.float64)
        header = [_VERSION, self.task_id, self.path_length, float(self.sim_exception)]
        out[:_HEADER] = header + [n_rand, n_mj]
        parts = [self.obs, self.prev_obs, self.rand_vec, self.mj_state]
        offset = _HEADER
        for part in parts:
            out[offset : offset + part.size] = part
            offset += part.size
        if offset > SIM_STATE_DIM:
            raise ValueError(f"state needs {offset} floats, more than SIM_STATE_DIM")
        return out

    @classmethod
    def unpack(cls, vector: np.ndarray) -> SimState:
        vector = np.asarray(vector, dtype=np.float64)
        if vector.shape != (SIM_STATE_DIM,):
            raise ValueError(
                f"sim_state must have shape ({SIM_STATE_DIM},), got {tuple(vector.shape)}"
            )
        if not np.isfinite(vector).all():
            raise ValueError("sim_state holds NaN or infinite values; it is corrupt")
        if vector[0] != _VERSION:
            raise ValueError(
                f"sim_state has format version {vector[0]}, expected {_VERSION}: it was not "
                "saved by this version of vlar_torchrl (or is not a sim_state at all)"
            )
        n_rand, n_mj = int(vector[4]), int(vector[5])
        offset = _HEADER
        sizes = [_OBS, _PREV, n_rand, n_mj]
        parts = []
        for size in sizes:
            parts.append(vector[offset : offset + size].copy())
            offset += size
        return cls(int(vector[1]), int(vector[2]), bool(vector[3]), *parts)


def capture(sim, task_id: int, obs: np.ndarray) -> np.ndarray:
    """Save the full state of the Meta-World env ``sim`` (whose last observation is ``obs``)."""
    mj_state = np.empty(mujoco.mj_stateSize(sim.model, _SPEC), dtype=np.float64)
    mujoco.mj_getState(sim.model, sim.data, mj_state, _SPEC)
    return SimState(
        task_id=task_id,
        path_length=sim.curr_path_length,
        sim_exception=sim._did_see_sim_exception,
        obs=np.asarray(obs, dtype=np.float64),
        prev_obs=np.asarray(sim._prev_obs, dtype=np.float64),
        rand_vec=np.asarray(sim._last_rand_vec, dtype=np.float64),
        mj_state=mj_state,
    ).pack()


def layout_bytes(vector: np.ndarray) -> bytes:
    """The task id and layout (rand vec) of a saved state, as bytes (a dict key)."""
    vector = np.asarray(vector, dtype=np.float64)
    n_rand = int(vector[4])
    start = _HEADER + _OBS + _PREV
    return vector[1:2].tobytes() + vector[start : start + n_rand].tobytes()


def restore(sim, task_id: int, vector: np.ndarray, reset_layout) -> np.ndarray:
    """Restore ``sim`` to a saved state and return the observation at that state.

    Args:
        sim: a Meta-World env of the task the state was saved from.
        task_id: that task's id, checked against the one in the state.
        vector: a vector made by :func:`capture`.
        reset_layout: ``callable(rand_vec)`` that resets ``sim`` to a layout; called only
            when the saved layout differs from the current one.
    """
    state = SimState.unpack(vector)
    if state.task_id != task_id:
        from .tasks import all_tasks

        saved = all_tasks()[state.task_id] if 0 <= state.task_id < 50 else state.task_id
        raise ValueError(
            f"sim_state was saved from task {saved!r}, but this env runs "
            f"{all_tasks()[task_id]!r}; restore it into an env of the same task"
        )
    expected = mujoco.mj_stateSize(sim.model, _SPEC)
    if state.mj_state.size != expected:
        raise ValueError(
            f"sim_state holds {state.mj_state.size} MuJoCo state values, the model needs "
            f"{expected}; it is corrupt or from another Meta-World version"
        )
    if sim._last_rand_vec is None or not np.array_equal(sim._last_rand_vec, state.rand_vec):
        reset_layout(state.rand_vec)
    mujoco.mj_setState(sim.model, sim.data, state.mj_state, _SPEC)
    # mj_forward refreshes derived quantities (site and body positions) but overwrites the
    # warm start, so the state is set once more after it.
    mujoco.mj_forward(sim.model, sim.data)
    mujoco.mj_setState(sim.model, sim.data, state.mj_state, _SPEC)
    sim.curr_path_length = state.path_length
    sim._did_see_sim_exception = state.sim_exception
    sim._prev_obs = state.prev_obs.copy()
    sim._last_stable_obs = state.obs.copy()
    return state.obs
