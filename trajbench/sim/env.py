"""`ClosedLoopEnv`: a PettingZoo `ParallelEnv` that replays one scene with some agents controlled.

The focal and scored tracks (AV1: the AGENT, the only focal track) are the agents; every other
track replays its log, including tracks that appear mid-scene (they are background: the agent set
is fixed at reset, as the PettingZoo contract wants). The simulation starts at the last observed
step (AV1: 19 of 50, AV2: 49 of 110) and runs over the future horizon.

* **Action** ``[S, 2]`` float32 (``S = action_steps``, default 1): the agent's next S positions
  in its **local frame at the current step** (origin at its position, x along its heading). One
  env step advances S time steps; steps past the horizon are ignored.
* **Observation** ``[H, 2]`` float32 (``H = history_steps``): the agent's last H positions (the
  current one last, so it is 0) in the same local frame.
* **State** (`state`) ``[N + L * P, 3]`` float32 in the **state frame** (city frame minus
  ``origin``, the focal position at the start step): one row per track ``(x, y, present)`` at the
  current step (0 where absent), then the map, ``P`` = `LANE_POINTS` resampled centerline points
  per lane ``(x, y, 1)``.
* **Reward**: minus the mean distance (m) to the logged positions over the step's time steps.
* **Info** per agent: ``collision`` / ``offroad`` (1.0 when induced at the step's last time step:
  a collision the log does not have at that step, off-road where the log is on-road),
  ``displacement`` (m to the log) and ``time_step``.
* **Termination**: per agent on an induced collision or off-road when `SimConfig` asks for it (a
  terminated agent then stands still); all remaining agents truncate at the end of the horizon.

Headings follow `trajbench.sim.kinematics.step_heading` (the dataset's heading up to the start
step where it has one). Positions are kept in float64.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from trajbench.geometry import interpolate_along, polyline_lengths, rotation_matrix
from trajbench.scene import Scene, SceneError, TrackCategory
from trajbench.sim.kinematics import MIN_HEADING_STEP, log_headings, step_heading
from trajbench.sim.safety import COLLISION_DISTANCE, box_sizes, collisions, drivable

#: resampled centerline points per lane in `ClosedLoopEnv.state`
LANE_POINTS = 10


@dataclass(frozen=True)
class SimConfig:
    """Options of `ClosedLoopEnv`.

    Args:
        history_steps: observation length H (at most the observed steps).
        action_steps: positions per action S (time steps per env step).
        max_step: action-space bound, metres per time step (the action is not clipped).
        controlled: "scored" (focal + scored tracks) or "focal" (the focal track only).
        collision: "box" (oriented boxes of default sizes) or "distance" (centres < 1 m).
        terminate_on_collision / terminate_on_offroad: end an agent at an induced event.
        min_heading_step: metres per step below which the heading is held.
    """

    history_steps: int = 10
    action_steps: int = 1
    max_step: float = 10.0
    controlled: str = "scored"
    collision: str = "box"
    terminate_on_collision: bool = False
    terminate_on_offroad: bool = False
    min_heading_step: float = MIN_HEADING_STEP


class ClosedLoopEnv(ParallelEnv):
    """Closed-loop replay of `scene` (module docstring); agents are named by their track ids."""

    metadata = {"name": "trajbench_closed_loop_v0", "render_modes": [], "is_parallelizable": True}

    def __init__(self, scene: Scene, config: SimConfig | None = None) -> None:
        self.config = config or SimConfig()
        self.scene = scene
        meta, tracks = scene.meta, scene.tracks
        src = meta.source or meta.scenario_id
        if meta.future_steps == 0:
            raise SceneError(src, "scene has no future steps: nothing to replay in closed loop")
        if self.config.controlled not in ("scored", "focal"):
            raise ValueError(f"controlled must be 'scored' or 'focal', got "
                             f"{self.config.controlled!r}")
        self.start = meta.observed_steps - 1
        if not 1 <= self.config.history_steps <= meta.observed_steps:
            raise ValueError(f"history_steps must be in [1, {meta.observed_steps}], got "
                             f"{self.config.history_steps}")
        if self.config.action_steps < 1:
            raise ValueError(f"action_steps must be >= 1, got {self.config.action_steps}")
        floor = TrackCategory.FOCAL if self.config.controlled == "focal" else TrackCategory.SCORED
        self.controlled = np.flatnonzero(tracks.categories >= floor)
        focal = int(np.flatnonzero(self.controlled == scene.focal_index)[0])
        self.controlled = np.concatenate([[scene.focal_index],
                                          np.delete(self.controlled, focal)]).astype(np.int64)
        self.possible_agents = [tracks.ids[i] for i in self.controlled]
        self.agent_index = {a: k for k, a in enumerate(self.possible_agents)}
        self.num_steps = scene.num_steps
        self.origin = tracks.positions[scene.focal_index, self.start].copy()
        self.sizes = box_sizes(tracks.object_types)
        self.log_headings = self._log_headings()
        self._lanes = self._lane_points()
        s, bound = self.config.action_steps, self.config.max_step
        limit = np.repeat(bound * np.arange(1, s + 1, dtype=np.float32)[:, None], 2, axis=1)
        self._action_space = spaces.Box(-limit, limit, dtype=np.float32)
        h = self.config.history_steps
        self._observation_space = spaces.Box(-1e5, 1e5, shape=(h, 2), dtype=np.float32)
        self.state_space = spaces.Box(-np.inf, np.inf, shape=(len(tracks) + len(self._lanes), 3),
                                      dtype=np.float32)
        self.observation_spaces = {a: self._observation_space for a in self.possible_agents}
        self.action_spaces = {a: self._action_space for a in self.possible_agents}
        self.agents: list[str] = []
        self.reset()

    # ---- PettingZoo API ---------------------------------------------------------------------

    def observation_space(self, agent: str) -> spaces.Box:
        return self.observation_spaces[agent]

    def action_space(self, agent: str) -> spaces.Box:
        return self.action_spaces[agent]

    def reset(self, seed: int | None = None, options: dict | None = None):
        """Back to the start step with the logged history; returns ``(observations, infos)``."""
        if seed is not None:
            for i, agent in enumerate(self.possible_agents):
                self.action_spaces[agent].seed(seed + i)
        tracks = self.scene.tracks
        self.t = self.start
        self.positions = tracks.positions.astype(np.float64).copy()
        self.positions[self.controlled, self.start + 1:] = np.nan
        self.valid = tracks.valid.copy()
        self.headings = self.log_headings.copy()
        self.headings[self.controlled, self.start + 1:] = np.nan
        self.agents = list(self.possible_agents)
        self.terminated: set[str] = set()
        self.events = {"collision": np.zeros((len(self.controlled), self.num_steps), bool),
                       "offroad": np.zeros((len(self.controlled), self.num_steps), bool)}
        self._span = (self.t, self.t + 1)  # time steps covered by the last env step
        obs = {a: self.observe(a) for a in self.agents}
        infos = {a: self._info(a) for a in self.agents}
        return obs, infos

    def step(self, actions: dict):
        """Advance ``action_steps`` time steps; returns the five PettingZoo dictionaries."""
        acting = list(self.agents)
        if not acting:
            return {}, {}, {}, {}, {}
        live = np.array([self.agent_index[a] for a in acting], dtype=np.int64)
        local = self._check_actions(actions, acting)  # [M, S, 2]
        rot = rotation_matrix(self.headings[self.controlled[live], self.t])  # [M, 2, 2]
        here = self.positions[self.controlled[live], self.t]  # [M, 2]
        targets = np.einsum("msj,mij->msi", local, rot) + here[:, None]  # local -> city
        n = min(self.config.action_steps, self.num_steps - 1 - self.t)
        reward = np.zeros(len(acting))
        for k in range(n):
            self._advance(targets[:, k], live)
            logged = self.scene.tracks.positions[self.controlled[live], self.t]
            reward -= np.linalg.norm(self.positions[self.controlled[live], self.t] - logged,
                                     axis=-1) / n
            self._check_events()
        term_events = [e for e, on in (("collision", self.config.terminate_on_collision),
                                       ("offroad", self.config.terminate_on_offroad)) if on]
        end = self.t >= self.num_steps - 1
        self._span = (self.t - n + 1, self.t + 1)
        obs, rewards, terms, truncs, infos = {}, {}, {}, {}, {}
        for j, agent in enumerate(acting):
            k = self.agent_index[agent]
            hit = any(self.events[e][k, slice(*self._span)].any() for e in term_events)
            obs[agent], rewards[agent], infos[agent] = self.observe(agent), float(reward[j]), \
                self._info(agent)
            terms[agent], truncs[agent] = bool(hit), bool(end and not hit)
            if hit:
                self.terminated.add(agent)
        self.agents = [a for a in acting if not (terms[a] or truncs[a])]
        return obs, rewards, terms, truncs, infos

    def observe(self, agent: str) -> np.ndarray:
        """``[H, 2]`` float32: the agent's last H positions in its local frame at this step."""
        i = self.controlled[self.agent_index[agent]]
        h = self.config.history_steps
        past = self.positions[i, self.t - h + 1: self.t + 1]
        rot = rotation_matrix(self.headings[i, self.t])
        return ((past - self.positions[i, self.t]) @ rot).astype(np.float32)

    def state(self) -> np.ndarray:
        """``[N + L * P, 3]`` float32 tracks and map in the state frame (module docstring)."""
        present = self.valid[:, self.t]
        rows = np.where(present[:, None], self.positions[:, self.t] - self.origin, 0.0)
        tracks = np.concatenate([rows, present[:, None].astype(np.float64)], axis=1)
        return np.concatenate([tracks, self._lanes]).astype(np.float32)

    def render(self) -> None:
        return None

    def close(self) -> None:
        return None

    # ---- helpers for policies and metrics ---------------------------------------------------

    @property
    def done(self) -> bool:
        return not self.agents

    def city_to_action(self, agent: str, points: np.ndarray) -> np.ndarray:
        """City-frame ``points [S, 2]`` → the agent's action (its local frame at this step)."""
        i = self.controlled[self.agent_index[agent]]
        rot = rotation_matrix(self.headings[i, self.t])
        return (np.asarray(points, dtype=np.float64) - self.positions[i, self.t]) @ rot

    def trajectories(self) -> np.ndarray:
        """``[N, T, 2]`` city-frame positions: log for background, simulated for the agents
        (NaN after the current step)."""
        return self.positions.copy()

    # ---- internals --------------------------------------------------------------------------

    def _log_headings(self) -> np.ndarray:
        """``[N, T]`` logged headings (city frame) under the simulation's own rule.

        Background tracks: the dataset's headings, else `log_headings`. Agents: the same up to
        the start step, then `step_heading` over their logged positions, exactly as the
        simulation would move them, so that a log replay reproduces these headings.
        """
        tr, idx, start = self.scene.tracks, self.controlled, self.start
        if tr.headings is not None:
            out = tr.headings.astype(np.float64).copy()
        else:
            lookahead = np.full(len(tr), self.num_steps - 1)
            lookahead[idx] = start
            out = log_headings(tr.positions, tr.valid, lookahead, self.config.min_heading_step)
        for k in range(start + 1, self.num_steps):
            out[idx, k] = step_heading(out[idx, k - 1], tr.positions[idx, k - 1],
                                       tr.positions[idx, k], self.config.min_heading_step)
        return out

    def _lane_points(self) -> np.ndarray:
        rows = []
        for lane in self.scene.map.lanes:
            length = polyline_lengths(lane.centerline)[-1]
            pts = interpolate_along(lane.centerline, np.linspace(0.0, length, LANE_POINTS))
            rows.append(np.concatenate([pts - self.origin, np.ones((LANE_POINTS, 1))], axis=1))
        return np.concatenate(rows) if rows else np.zeros((0, 3))

    def _check_actions(self, actions: dict, acting: list[str]) -> np.ndarray:
        src = self.scene.meta.source or self.scene.meta.scenario_id
        unknown = [a for a in actions if a not in self.agent_index]
        if unknown:
            raise ValueError(f"{src}: actions for unknown agents {unknown}; agents are "
                             f"{self.possible_agents}")
        s = self.config.action_steps
        out = np.zeros((len(acting), s, 2))
        for j, agent in enumerate(acting):
            if agent not in actions:
                raise ValueError(f"{src}: no action for live agent {agent!r} at step {self.t}")
            a = np.asarray(actions[agent], dtype=np.float64)
            if a.size != 2 * s:
                raise ValueError(f"{src}: action of agent {agent!r} has shape {a.shape}, "
                                 f"expected ({s}, 2)")
            if not np.all(np.isfinite(a)):
                raise ValueError(f"{src}: action of agent {agent!r} at step {self.t} is not "
                                 f"finite: {a.tolist()}")
            out[j] = a.reshape(s, 2)
        return out

    def _advance(self, targets: np.ndarray, live: np.ndarray) -> None:
        """One time step: live agents move to ``targets [M, 2]``, terminated ones stand still."""
        t, idx = self.t, self.controlled
        self.positions[idx, t + 1] = self.positions[idx, t]
        self.headings[idx, t + 1] = self.headings[idx, t]
        self.positions[idx[live], t + 1] = targets
        self.headings[idx[live], t + 1] = step_heading(
            self.headings[idx[live], t], self.positions[idx[live], t], targets,
            self.config.min_heading_step)
        self.t = t + 1

    def _check_events(self) -> None:
        """Record induced collisions and off-road of every agent at the current step."""
        t, idx, tr = self.t, self.controlled, self.scene.tracks
        present = self.valid[:, t]
        method = self.config.collision
        sim = collisions(idx, self.positions[:, t], self.headings[:, t], present, self.sizes,
                         method, COLLISION_DISTANCE)
        log = collisions(idx, tr.positions[:, t], self.log_headings[:, t], present, self.sizes,
                         method, COLLISION_DISTANCE)
        self.events["collision"][:, t] = (sim & ~log).any(axis=1)
        on_sim = drivable(self.positions[idx, t], self.scene.map)
        if on_sim is not None:
            on_log = drivable(tr.positions[idx, t], self.scene.map)
            self.events["offroad"][:, t] = ~on_sim & on_log

    def _info(self, agent: str) -> dict[str, float]:
        k = self.agent_index[agent]
        i = self.controlled[k]
        disp = np.linalg.norm(self.positions[i, self.t] - self.scene.tracks.positions[i, self.t])
        span = slice(*self._span)
        return {"collision": float(self.events["collision"][k, span].any()),
                "offroad": float(self.events["offroad"][k, span].any()),
                "displacement": float(disp), "time_step": float(self.t)}
