"""Contact-rich tactile tasks and their scripted experts.

Every task hides from the camera what touch can sense:

* ``LiftBottle-v0``: bottle mass (log-uniform 0.05-1.0 kg) and friction. Too little squeeze slips, too much
  crushes the (thin-walled) bottle. Expert: grip force tracks the marker shear (the weight it carries).
* ``LiftCan-v0``: can friction (log-uniform 0.25-1.0, wet/oily). Expert: slip-reactive (squeeze harder
  while markers smear / the can slips, lift only when it holds).
* ``InsertTube-v0``: the tube's in-hand offset along the pad (+-8 mm, about one camera pixel). Expert: aligns
  the sensed tube (contact-patch position) over the hole, not the hand. Starts in contact by default.
* ``PutBottleInShelf-v0``: a shelf at a hidden height inside an opaque cubby. Expert: lowers until touch-down
  (weight shear vanishes), then releases. Starts in contact (bottle in hand) by default.
* ``PullOutKey-v0``: hidden extraction friction (log-uniform 0.5-12 N) of a key in its slot. Expert: grip tracks the pulling shear;
  over-squeezing bends the key. Starts in contact by default.

Each task reports ``is_success`` and a touch-use metric in ``info``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from lerobot_caat.envs.tactile_env import FINGER_OPEN, MAX_GRIP_FORCE, MAX_POS_STEP

if TYPE_CHECKING:
    from lerobot_caat.envs.tactile_env import CaatTactileEnv

G = 9.81


@dataclass
class TaskStatus:
    success: bool = False
    failed: bool = False
    reason: str = ""
    metrics: dict[str, float] = field(default_factory=dict)


def _quat_tilt(q: np.ndarray) -> float:
    """Angle (rad) between a body's z axis and world z, from its quaternion (w, x, y, z)."""
    w, x, y, _ = q
    zz = 1 - 2 * (x * x + y * y)
    return float(np.arccos(np.clip(zz, -1, 1)))


class TactileTask:
    """Base class: object MJCF, randomisation, success/touch metrics and a scripted expert."""

    name: str = ""
    description: str = ""
    # The `info` key that reports whether touch was used (the headline touch-use metric of the task).
    touch_metric: str = ""
    default_contact_at_start: bool = False
    max_episode_steps: int = 150

    def __init__(self) -> None:
        self.env: CaatTactileEnv | None = None

    # -- to implement
    def objects_xml(self) -> str:
        raise NotImplementedError

    def bind(self, env: CaatTactileEnv) -> None:
        self.env = env

    def reset(self, rng: np.random.Generator, contact_at_start: bool) -> None:
        raise NotImplementedError

    def evaluate(self) -> TaskStatus:
        raise NotImplementedError

    def make_expert(self, seed: int, touch_blind: bool = False) -> Expert:
        raise NotImplementedError

    def before_substep(self) -> None:
        """Hook called before every physics substep (task-specific forces)."""

    # -- helpers
    def _free_body(self, name: str) -> tuple[int, int, int]:
        m = self.env.model
        j = m.body(name).jntadr[0]
        return m.body(name).id, m.jnt_qposadr[j], m.jnt_dofadr[j]

    def _set_free(self, qadr: int, pos: np.ndarray, quat: np.ndarray | None = None) -> None:
        q = self.env.data.qpos
        q[qadr : qadr + 3] = pos
        q[qadr + 3 : qadr + 7] = (1, 0, 0, 0) if quat is None else quat

    def _set_mass(self, body: int, mass: float) -> None:
        """Set a body's mass, scaling its compiled inertia (absolute, so episodes never depend on history)."""
        m = self.env.model
        if not hasattr(self, "_unit_inertia"):
            self._unit_inertia = {}
        if body not in self._unit_inertia:
            self._unit_inertia[body] = (m.body_inertia[body] / m.body_mass[body]).copy()
        m.body_mass[body] = mass
        m.body_inertia[body] = self._unit_inertia[body] * mass


# ---------------------------------------------------------------------------------------------------------
# Experts
# ---------------------------------------------------------------------------------------------------------
class Expert:
    """Scripted policy with privileged state. ``act(obs)`` returns the absolute 5-D action.

    Gaussian noise (seeded per episode) is added to its targets, so the recorded actions stay the
    informative targets the expert aims for.
    """

    def __init__(self, task: TactileTask, seed: int, touch_blind: bool = False) -> None:
        self.task = task
        self.env = task.env
        self.rng = np.random.default_rng(seed)
        self.touch_blind = touch_blind
        self.phase = 0
        self.t = 0
        self.grip = -0.5
        self.pos = self.env.hand_pos.copy()
        self.yaw = 0.0
        self.pos_noise = 0.0012
        self.grip_noise = 0.008

    def move_towards(self, goal: np.ndarray, max_step: float = MAX_POS_STEP * 0.9) -> bool:
        """Advance the commanded position towards ``goal`` (<= max_step); True once the hand is there."""
        delta = np.asarray(goal, float) - self.pos
        self.pos = self.pos + np.clip(delta, -max_step, max_step)
        return bool(np.linalg.norm(self.env.hand_pos - goal) < 0.004 and np.linalg.norm(delta) < 1e-3)

    def action(self) -> np.ndarray:
        self.t += 1
        noise = np.concatenate([self.rng.normal(0, self.pos_noise, 3), [0.0]])
        grip = float(np.clip(self.grip + self.rng.normal(0, self.grip_noise), -1, 1))
        return np.concatenate([self.pos + noise[:3], [self.yaw], [grip]]).astype(np.float32)

    def act(self, obs: dict | None = None) -> np.ndarray:
        raise NotImplementedError

    # shared helpers
    def both_pads_touch(self) -> bool:
        return all(p.contact for p in self.env.pads)

    def vertical_shear(self) -> float:
        """Total upward load carried by the pads (N): what the marker shear shows."""
        return float(abs(sum(p.shear[1] for p in self.env.pads)))


class GraspLiftExpert(Expert):
    """Approach, descend, close gently, then lift with a grip rule: shear-tracking, slip-reactive or constant."""

    def __init__(
        self,
        task: TactileTask,
        seed: int,
        touch_blind: bool,
        *,
        grasp_xy: Callable[[], np.ndarray],
        grasp_z: float,
        lift_dz: float,
        grip0: float,
        rule: str,
        mu_min: float = 0.7,
        gain: float = 1.35,
        blind_grip: float = 0.3,
        slip_boost: bool = False,
    ) -> None:
        super().__init__(task, seed, touch_blind)
        self.grasp_xy, self.grasp_z, self.lift_dz = grasp_xy, grasp_z, lift_dz
        self.grip0, self.rule, self.mu_min, self.gain, self.blind_grip = grip0, rule, mu_min, gain, blind_grip
        self.slip_boost = slip_boost
        self.closed_steps = 0
        if self.both_pads_touch():  # contact at start: already grasped
            self.phase, self.grip = 3, self.env.grip_command
            self.pos = self.env.hand_pos.copy()

    def grip_rule(self) -> float:
        if self.touch_blind:
            return self.blind_grip
        if self.rule == "shear":
            need = self.gain * self.vertical_shear() / (2 * self.mu_min)
            return float(np.clip(max(self.grip0, need / MAX_GRIP_FORCE), -1, 1))
        return self.grip  # slip rule updates self.grip itself

    def slipping(self, threshold: float = 0.01) -> bool:
        return self.task.slip_speed() > threshold

    def act(self, obs: dict | None = None) -> np.ndarray:
        xy = np.asarray(self.grasp_xy(), float)
        if self.phase == 0:  # above the object, open
            self.grip = -0.5
            if self.move_towards(np.array([*xy, self.grasp_z + 0.09])):
                self.phase = 1
        elif self.phase == 1:  # descend
            if self.move_towards(np.array([*xy, self.grasp_z])):
                self.phase = 2
        elif self.phase == 2:  # close gently until both pads touch
            self.grip = self.grip0
            if self.both_pads_touch():
                self.closed_steps += 1
            if self.closed_steps >= 3:
                self.phase = 3
        else:  # lift with the grip rule
            if self.rule == "slip" and not self.touch_blind:
                if self.slipping():
                    self.grip = min(1.0, self.grip + 0.05)
                else:
                    self.pos[2] += self.lift_dz
            elif self.slip_boost and not self.touch_blind and self.slipping(0.03):
                # shear tracking saturates while the pads slide: squeeze harder and hold height
                self.grip = min(1.0, max(self.grip, self.grip_rule()) + 0.04)
            else:
                if self.touch_blind:
                    self.grip = self.blind_grip
                elif self.slip_boost:
                    self.grip = max(self.grip, self.grip_rule())
                else:
                    self.grip = self.grip_rule()
                self.pos[2] += self.lift_dz
        return self.action()


# ---------------------------------------------------------------------------------------------------------
# Lift tasks
# ---------------------------------------------------------------------------------------------------------
class _LiftTask(TactileTask):
    obj = "bottle"
    radius = 0.027
    half_h = 0.06
    rgba = "0.2 0.5 0.85 1"
    lift_height = 0.05
    crush_ratio = 2.2
    crush_offset = 1.0
    rule = "shear"
    grip0 = 0.06
    blind_grip = 0.3  # best constant squeeze found by `bench_envs.py sweep`

    def objects_xml(self) -> str:
        return f"""
    <body name="{self.obj}" pos="0 0 {self.half_h}">
      <freejoint name="{self.obj}"/>
      <geom name="{self.obj}" type="cylinder" size="{self.radius} {self.half_h}" mass="0.3" rgba="{self.rgba}"
            friction="0.8 0.01 0.0005" condim="4"/>
      <geom name="{self.obj}_cap" type="cylinder" size="{self.radius * 0.45} 0.01"
            pos="0 0 {self.half_h + 0.01}" mass="0.001" rgba="0.9 0.9 0.9 1" contype="0" conaffinity="0"/>
    </body>"""

    def bind(self, env: CaatTactileEnv) -> None:
        super().bind(env)
        self.body, self.qadr, self.dadr = self._free_body(self.obj)
        self.geom = env.model.geom(self.obj).id

    def sample_params(self, rng: np.random.Generator) -> tuple[float, float]:
        raise NotImplementedError

    def reset(self, rng: np.random.Generator, contact_at_start: bool) -> None:
        env = self.env
        self.mass, self.mu = self.sample_params(rng)
        self._set_mass(self.body, self.mass)
        env.model.geom_friction[self.geom, 0] = self.mu
        self.required_force = self.mass * G / (2 * self.mu)
        self.crush_force = self.crush_ratio * self.required_force + self.crush_offset
        xy = rng.uniform(-0.04, 0.04, 2)
        self._set_free(self.qadr, np.array([*xy, self.half_h]))
        self.peak_force = 0.0
        self.grasp_z = self.half_h + 0.005
        if contact_at_start:
            env.set_hand(np.array([*xy, self.grasp_z]), 0.0, (FINGER_OPEN - self.radius - 0.001,) * 2)
            env._target[4] = self.grip0
            env.settle(0.3)
        else:
            start = np.array([*rng.uniform(-0.05, 0.05, 2), rng.uniform(0.17, 0.22)])
            env.set_hand(start)
            env.settle(0.05)

    def object_height(self) -> float:
        return float(self.env.data.qpos[self.qadr + 2] - self.half_h)

    def slip_speed(self) -> float:
        """Vertical speed of the object relative to the hand (m/s) while both pads touch it."""
        env = self.env
        vz_obj = env.data.qvel[self.dadr + 2]
        vz_hand = env.data.qvel[env._dof["hand_z"]]
        return float(abs(vz_hand - vz_obj))

    def evaluate(self) -> TaskStatus:
        env = self.env
        self.peak_force = max(self.peak_force, env.grip_force)
        h = self.object_height()
        status = TaskStatus()
        status.metrics = {
            "peak_grip_force": self.peak_force,
            "required_grip_force": self.required_force,
            "grip_force_ratio": self.peak_force / self.required_force,
            "object_height": h,
        }
        if env.grip_force > self.crush_force:
            status.failed, status.reason = True, "crushed"
        elif h > self.lift_height and all(p.contact for p in env.pads):
            status.success = True
        elif h < -0.03 or _quat_tilt(env.data.qpos[self.qadr + 3 : self.qadr + 7]) > 1.0:
            status.failed, status.reason = True, "dropped"
        return status

    def make_expert(self, seed: int, touch_blind: bool = False) -> Expert:
        return GraspLiftExpert(
            self,
            seed,
            touch_blind,
            grasp_xy=lambda: self.env.data.qpos[self.qadr : self.qadr + 2].copy(),
            grasp_z=self.half_h + 0.005,
            lift_dz=0.004,
            grip0=self.grip0,
            rule=self.rule,
            blind_grip=self.blind_grip,
        )


class LiftBottleTask(_LiftTask):
    name = "LiftBottle-v0"
    touch_metric = "grip_force_ratio"
    description = "Lift the bottle without crushing it or letting it slip."

    def sample_params(self, rng: np.random.Generator) -> tuple[float, float]:
        mass = float(np.exp(rng.uniform(np.log(0.05), np.log(1.0))))
        return mass, float(rng.uniform(0.7, 1.0))


class LiftCanTask(_LiftTask):
    name = "LiftCan-v0"
    touch_metric = "grip_force_ratio"
    description = "Lift the slippery can without crushing it."
    obj = "can"
    radius = 0.032
    half_h = 0.05
    rgba = "0.8 0.25 0.2 1"
    crush_ratio = 1.8
    rule = "slip"
    grip0 = 0.08
    blind_grip = 0.45  # best constant squeeze found by `bench_envs.py sweep`

    def sample_params(self, rng: np.random.Generator) -> tuple[float, float]:
        return float(rng.uniform(0.3, 0.4)), float(np.exp(rng.uniform(np.log(0.25), np.log(1.0))))


# ---------------------------------------------------------------------------------------------------------
# InsertTube
# ---------------------------------------------------------------------------------------------------------
class InsertTubeExpert(Expert):
    def __init__(self, task: InsertTubeTask, seed: int, touch_blind: bool) -> None:
        super().__init__(task, seed, touch_blind)
        self.grip = 0.25
        self.lift_done = False
        if self.both_pads_touch():
            self.phase = 3
        self.pos = self.env.hand_pos.copy()

    def act(self, obs: dict | None = None) -> np.ndarray:
        t: InsertTubeTask = self.task
        env = self.env
        if self.phase == 0:  # above the nominal tube location, open
            self.grip = -0.5
            if self.move_towards(np.array([*t.nominal_xy, 0.14])):
                self.phase = 1
        elif self.phase == 1:
            if self.move_towards(np.array([*t.nominal_xy, t.half_h + 0.013])):
                self.phase = 2
        elif self.phase == 2:
            self.grip = 0.25
            if self.both_pads_touch():
                self.t_closed = getattr(self, "t_closed", 0) + 1
                if self.t_closed >= 3:
                    self.phase = 3
        elif self.phase == 3:  # lift clear, then carry the sensed tube (not the hand) above the hole
            tube = t.tube_pos()
            offset = np.zeros(2) if self.touch_blind else tube[:2] - env.hand_pos[:2]  # sensed in-hand offset
            hand_above_bottom = env.hand_pos[2] - (tube[2] - t.half_h)
            goal = np.array([*(t.hole_xy - offset), t.block_top + 0.015 + hand_above_bottom])
            if env.hand_pos[2] < goal[2] - 0.005:
                self.move_towards(np.array([*self.pos[:2], goal[2]]))
            elif self.move_towards(goal):
                self.goal_xy = goal[:2]
                self.phase = 4
        else:  # descend, keeping the alignment chosen above the hole
            self.pos[:2] = self.goal_xy
            self.pos[2] -= 0.004
        return self.action()


class InsertTubeTask(TactileTask):
    name = "InsertTube-v0"
    touch_metric = "insertion_offset_error"
    description = "Insert the tube held in the gripper into the hole."
    default_contact_at_start = True
    radius = 0.011
    half_h = 0.045
    clearance = 0.002
    block_top = 0.05
    jam_error = 0.0035

    def objects_xml(self) -> str:
        a = self.radius + self.clearance
        w = 0.04
        hz = self.block_top / 2
        side = (w - a) / 2
        walls = [
            (a + side, 0, side, w),
            (-(a + side), 0, side, w),
            (0, a + side, a, side),
            (0, -(a + side), a, side),
        ]
        geoms = "\n".join(
            f'<geom name="hole_wall{i}" type="box" pos="{x} {y} {hz}" size="{sx} {sy} {hz}" '
            f'rgba="0.35 0.55 0.35 1" friction="0.5 0.01 0.0005"/>'
            for i, (x, y, sx, sy) in enumerate(walls)
        )
        return f"""
    <body name="hole_block" pos="0.05 0 0">{geoms}</body>
    <body name="tube" pos="0 0 {self.half_h}">
      <freejoint name="tube"/>
      <geom name="tube" type="cylinder" size="{self.radius} {self.half_h}" mass="0.04" rgba="0.9 0.75 0.2 1"
            friction="1.0 0.01 0.0005" condim="4"/>
    </body>"""

    def bind(self, env: CaatTactileEnv) -> None:
        super().bind(env)
        self.body, self.qadr, self.dadr = self._free_body("tube")
        self.block = env.model.body("hole_block").id

    def tube_pos(self) -> np.ndarray:
        return self.env.data.qpos[self.qadr : self.qadr + 3].copy()

    def reset(self, rng: np.random.Generator, contact_at_start: bool) -> None:
        env = self.env
        self.hole_xy = np.array([rng.uniform(0.0, 0.08), rng.uniform(-0.08, 0.08)])
        env.model.body_pos[self.block] = [*self.hole_xy, 0.0]
        self.offset = float(rng.uniform(-0.008, 0.008))
        self.offset_error = -1.0
        self.lifted = False
        closure = (FINGER_OPEN - self.radius - 0.001,) * 2
        if contact_at_start:
            hand = np.array([rng.uniform(-0.1, -0.04), rng.uniform(-0.06, 0.06), rng.uniform(0.13, 0.16)])
            dz = -0.012 + rng.uniform(-0.005, 0.005)  # held above its centre: its lower end must enter
            self._set_free(self.qadr, hand + np.array([self.offset, 0.0, dz]))
            env.set_hand(hand, 0.0, closure)
            env._target[4] = 0.25
            env.settle(0.3)
            self.nominal_xy = hand[:2]
        else:
            self.nominal_xy = np.array([rng.uniform(-0.1, -0.04), rng.uniform(-0.06, 0.06)])
            self._set_free(
                self.qadr, np.array([self.nominal_xy[0] + self.offset, self.nominal_xy[1], self.half_h])
            )
            env.set_hand(np.array([*rng.uniform(-0.05, 0.05, 2), 0.2]))
            env.settle(0.05)

    def evaluate(self) -> TaskStatus:
        tube = self.tube_pos()
        bottom = tube[2] - self.half_h
        err = float(np.linalg.norm(tube[:2] - self.hole_xy))
        if self.offset_error < 0 and bottom < self.block_top + 0.004 and err < 0.03:
            self.offset_error = err
        status = TaskStatus(
            metrics={"insertion_offset_error": self.offset_error, "in_hand_offset": abs(self.offset)}
        )
        self.lifted = self.lifted or bottom > 0.01
        if self.offset_error > self.jam_error:
            status.failed, status.reason = True, "jammed"
        elif bottom < self.block_top - 0.02 and err < self.radius + self.clearance:
            status.success = True
        elif self.lifted and bottom < 0.005 and err > 0.03:
            status.failed, status.reason = True, "dropped"
        return status

    def make_expert(self, seed: int, touch_blind: bool = False) -> Expert:
        return InsertTubeExpert(self, seed, touch_blind)


# ---------------------------------------------------------------------------------------------------------
# PutBottleInShelf
# ---------------------------------------------------------------------------------------------------------
class ShelfExpert(Expert):
    def __init__(self, task: PutBottleInShelfTask, seed: int, touch_blind: bool) -> None:
        super().__init__(task, seed, touch_blind)
        self.grip = 0.35
        self.pos = self.env.hand_pos.copy()
        if self.both_pads_touch():
            self.phase = 3
        self.closed = 0
        self.wait = 0
        self.stalled = 0
        self.last_z = np.inf

    def act(self, obs: dict | None = None) -> np.ndarray:
        t: PutBottleInShelfTask = self.task
        env = self.env
        carry_z = t.wall_top + 0.02 + t.half_h + 0.005
        if self.phase == 0:  # above the bottle, high enough to clear the cubby walls
            self.grip = -0.5
            if self.move_towards(np.array([*t.bottle_start_xy, max(t.half_h + 0.09, t.wall_top + 0.05)])):
                self.phase = 1
        elif self.phase == 1:
            if self.move_towards(np.array([*t.bottle_start_xy, t.half_h + 0.005])):
                self.phase = 2
        elif self.phase == 2:
            self.grip = 0.35
            self.closed += self.both_pads_touch()
            if self.closed >= 3:
                self.phase = 3
        elif self.phase == 3:  # lift (if needed) and carry above the cubby
            if env.hand_pos[2] < carry_z - 0.01:
                self.move_towards(np.array([*self.pos[:2], carry_z]))
            elif self.move_towards(np.array([*t.cubby_xy, carry_z])):
                self.phase = 4
        elif self.phase == 4:  # lower until touch-down (or to the nominal height when touch-blind)
            if self.touch_blind:
                z_release = t.nominal_shelf + t.half_h + 0.005
                self.pos[2] = max(z_release, self.pos[2] - 0.006)
                self.stalled = self.stalled + 1 if env.hand_pos[2] > self.last_z - 0.001 else 0
                self.last_z = env.hand_pos[2]
                if env.hand_pos[2] < z_release + 0.002 or self.stalled >= 3:
                    self.phase = 5
            else:
                if t.bottle_on_shelf():
                    self.phase = 5
                else:
                    self.pos[2] -= 0.006
        elif self.phase == 5:  # release, hold position
            self.grip = -0.6
            if not any(p.contact for p in env.pads):
                self.wait += 1
                if self.wait > 2:
                    self.phase = 6
        else:
            self.pos[2] += 0.006
        return self.action()


class PutBottleInShelfTask(TactileTask):
    name = "PutBottleInShelf-v0"
    touch_metric = "release_gap"
    description = "Put the bottle down on the shelf inside the cubby and release it gently."
    default_contact_at_start = True
    radius = 0.027
    half_h = 0.06
    wall_top = 0.14
    shelf_range = (0.03, 0.09)
    nominal_shelf = 0.06
    tolerance = 0.01

    def objects_xml(self) -> str:
        ix, iy, t = 0.04, 0.068, 0.006
        c = "0.45 0.35 0.3 1"
        hz = self.wall_top / 2
        walls = [
            (ix + t, 0, t, iy + 2 * t),
            (-(ix + t), 0, t, iy + 2 * t),
            (0, iy + t, ix, t),
            (0, -(iy + t), ix, t),
        ]
        geoms = "\n".join(
            f'<geom name="cubby_wall{i}" type="box" pos="{x} {y} {hz}" size="{sx} {sy} {hz}" rgba="{c}"/>'
            for i, (x, y, sx, sy) in enumerate(walls)
        )
        return f"""
    <body name="cubby" pos="0 0.08 0">{geoms}
      <geom name="cubby_floor_dark" type="box" pos="0 0 0.001" size="{ix} {iy} 0.001" rgba="0.12 0.1 0.1 1"
            contype="0" conaffinity="0"/>
    </body>
    <body name="shelf" pos="0 0.08 0.05">
      <geom name="shelf" type="box" pos="0 0 -0.005" size="{ix - 0.001} {iy - 0.001} 0.005" rgba="0.12 0.1 0.1 1"
            friction="0.8 0.01 0.0005"/>
    </body>
    <body name="bottle" pos="0 -0.1 {self.half_h}">
      <freejoint name="bottle"/>
      <geom name="bottle" type="cylinder" size="{self.radius} {self.half_h}" mass="0.3" rgba="0.2 0.5 0.85 1"
            friction="0.9 0.01 0.0005" condim="4"/>
    </body>"""

    def bind(self, env: CaatTactileEnv) -> None:
        super().bind(env)
        self.body, self.qadr, self.dadr = self._free_body("bottle")
        self.cubby = env.model.body("cubby").id
        self.shelf_body = env.model.body("shelf").id
        self.shelf_geom = env.model.geom("shelf").id
        self.bottle_geom = env.model.geom("bottle").id

    def bottle_on_shelf(self) -> bool:
        return bool(self.env.geom_contacts(self.bottle_geom, {self.shelf_geom}))

    def reset(self, rng: np.random.Generator, contact_at_start: bool) -> None:
        env = self.env
        self.cubby_xy = np.array([rng.uniform(-0.03, 0.03), rng.uniform(0.06, 0.10)])
        self.shelf_h = float(rng.uniform(*self.shelf_range))
        env.model.body_pos[self.cubby] = [*self.cubby_xy, 0.0]
        env.model.body_pos[self.shelf_body] = [*self.cubby_xy, self.shelf_h]
        self.touchdown_z = None
        self.released = False
        self.release_gap = -1.0
        self.press_depth = -1.0
        self.had_contact = False
        self.last_held_gap = 0.0
        self.free_steps = 0
        closure = (FINGER_OPEN - self.radius - 0.001,) * 2
        if contact_at_start:
            hand = np.array(
                [rng.uniform(-0.04, 0.04), self.cubby_xy[1] - rng.uniform(0.1, 0.16), rng.uniform(0.22, 0.25)]
            )
            self._set_free(self.qadr, hand - np.array([0, 0, 0.005]))
            env.set_hand(hand, 0.0, closure)
            env._target[4] = 0.35
            env.settle(0.3)
            self.bottle_start_xy = hand[:2]
        else:
            self.bottle_start_xy = np.array([rng.uniform(-0.04, 0.04), rng.uniform(-0.13, -0.09)])
            self._set_free(self.qadr, np.array([*self.bottle_start_xy, self.half_h]))
            env.set_hand(np.array([*rng.uniform(-0.05, 0.05, 2), 0.2]))
            env.settle(0.05)

    def evaluate(self) -> TaskStatus:
        env = self.env
        pos = env.data.qpos[self.qadr : self.qadr + 3]
        bottom = pos[2] - self.half_h
        touching = any(p.contact for p in env.pads)
        on_shelf = self.bottle_on_shelf()
        if touching:
            self.had_contact = True
            self.last_held_gap = max(0.0, float(bottom - self.shelf_h))
        if self.touchdown_z is None and on_shelf and touching:
            self.touchdown_z = float(env.hand_pos[2])
        if self.had_contact and not touching and not self.released:
            self.released = True
            self.release_gap = self.last_held_gap
            self.press_depth = (
                0.0 if self.touchdown_z is None else max(0.0, self.touchdown_z - env.hand_pos[2])
            )
        status = TaskStatus(metrics={"release_gap": self.release_gap, "press_depth": self.press_depth})
        if self.touchdown_z is not None and touching and self.touchdown_z - env.hand_pos[2] > self.tolerance:
            status.failed, status.reason = True, "pressed"
        elif self.released:
            if self.release_gap > self.tolerance:
                status.failed, status.reason = True, "dropped"
            else:
                self.free_steps = self.free_steps + 1 if not touching else 0
                upright = _quat_tilt(env.data.qpos[self.qadr + 3 : self.qadr + 7]) < 0.25
                if self.free_steps >= 3 and on_shelf and upright:
                    status.success = True
        return status

    def make_expert(self, seed: int, touch_blind: bool = False) -> Expert:
        return ShelfExpert(self, seed, touch_blind)


# ---------------------------------------------------------------------------------------------------------
# PullOutKey
# ---------------------------------------------------------------------------------------------------------
class PullOutKeyTask(TactileTask):
    name = "PullOutKey-v0"
    touch_metric = "grip_force_ratio"
    description = "Pull the key out of its slot without bending it."
    default_contact_at_start = True
    key_half = (0.012, 0.005, 0.03)
    key_z = 0.04
    mu = 0.8
    crush_ratio = 2.0
    crush_offset = 1.0
    grip0 = 0.06
    blind_grip = 0.2  # best constant squeeze found by `bench_envs.py sweep`

    def objects_xml(self) -> str:
        kx, ky, kz = self.key_half
        return f"""
    <body name="slot" pos="0 0 0">
      <geom name="slot" type="box" pos="0 0 0.0175" size="0.03 0.02 0.0175" rgba="0.3 0.3 0.35 1"
            contype="0" conaffinity="0"/>
      <body name="key" pos="0 0 {self.key_z}">
        <joint name="key" type="slide" axis="0 0 1" range="0 0.06" damping="0.2" armature="0.05"/>
        <geom name="key" type="box" size="{kx} {ky} {kz}" mass="0.02" rgba="0.85 0.7 0.25 1"
              friction="{self.mu} 0.01 0.0005" condim="4"/>
      </body>
    </body>"""

    def bind(self, env: CaatTactileEnv) -> None:
        super().bind(env)
        m = env.model
        self.slot = m.body("slot").id
        self.key_body = m.body("key").id
        self.key_geom = m.geom("key").id
        self.key_q = m.joint("key").qposadr[0]
        self.key_dof = m.joint("key").dofadr[0]

    def reset(self, rng: np.random.Generator, contact_at_start: bool) -> None:
        env = self.env
        self.key_xy = rng.uniform(-0.04, 0.04, 2)
        env.model.body_pos[self.slot] = [*self.key_xy, 0.0]
        self.extraction = float(np.exp(rng.uniform(np.log(0.5), np.log(12.0))))
        self.anchor = 0.0
        self.required_force = (self.extraction + 0.02 * G) / (2 * self.mu)
        self.crush_force = self.crush_ratio * self.required_force + self.crush_offset
        self.peak_force = 0.0
        self.grasp_z = self.key_z + 0.015
        if contact_at_start:
            env.set_hand(
                np.array([*self.key_xy, self.grasp_z]), 0.0, (FINGER_OPEN - self.key_half[1] - 0.001,) * 2
            )
            env._target[4] = self.grip0
            env.settle(0.3)
        else:
            env.set_hand(np.array([*rng.uniform(-0.05, 0.05, 2), rng.uniform(0.17, 0.22)]))
            env.settle(0.05)

    def slip_speed(self) -> float:
        env = self.env
        return float(abs(env.data.qvel[env._dof["hand_z"]] - env.data.qvel[self.key_dof]))

    def before_substep(self) -> None:
        """Stick-slip extraction friction: a stiff spring to a sticking point, saturating at the hidden force."""
        d = self.env.data
        k, c = 3000.0, 20.0
        f = -k * (d.qpos[self.key_q] - self.anchor) - c * d.qvel[self.key_dof]
        if abs(f) > self.extraction:
            f = np.sign(f) * self.extraction
            self.anchor = d.qpos[self.key_q] + f / k
        d.qfrc_applied[self.key_dof] = f

    def evaluate(self) -> TaskStatus:
        env = self.env
        self.peak_force = max(self.peak_force, env.grip_force)
        pulled = float(env.data.qpos[self.key_q])
        status = TaskStatus(
            metrics={
                "peak_grip_force": self.peak_force,
                "required_grip_force": self.required_force,
                "grip_force_ratio": self.peak_force / self.required_force,
                "pulled_out": pulled,
            }
        )
        if env.grip_force > self.crush_force:
            status.failed, status.reason = True, "bent"
        elif pulled > 0.045:
            status.success = True
        return status

    def make_expert(self, seed: int, touch_blind: bool = False) -> Expert:
        return GraspLiftExpert(
            self,
            seed,
            touch_blind,
            grasp_xy=lambda: self.key_xy,
            grasp_z=self.key_z + 0.015,
            lift_dz=0.003,
            grip0=self.grip0,
            rule="shear",
            mu_min=self.mu,
            gain=1.4,
            blind_grip=self.blind_grip,
            slip_boost=True,
        )


TASKS: dict[str, type[TactileTask]] = {
    t.name: t for t in (LiftBottleTask, LiftCanTask, InsertTubeTask, PutBottleInShelfTask, PullOutKeyTask)
}


def make_task(name: str) -> TactileTask:
    """Instantiate a task by its gym-style name."""
    if name not in TASKS:
        raise ValueError(f"Unknown caat_tactile task {name!r}. Valid tasks: {sorted(TASKS)}.")
    return TASKS[name]()


def make_expert(env: CaatTactileEnv, seed: int, touch_blind: bool = False) -> Expert:
    """Scripted expert for ``env`` (an unwrapped ``CaatTactileEnv``) after ``env.reset``."""
    return env.task_spec.make_expert(seed, touch_blind)
