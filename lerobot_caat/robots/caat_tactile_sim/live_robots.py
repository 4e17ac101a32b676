"""The connected ``caat_tactile_sim`` robots of this process, by robot id.

A teleoperator that plays the task's scripted expert needs the simulator's privileged state (object poses,
pad contacts), which no robot observation carries. ``lerobot-record`` and ``lerobot-rollout`` build the
robot and the teleoperator separately from their configs and run both in one process, so the robot
registers itself here on ``connect()`` (and leaves on ``disconnect()``) and the teleoperator looks it up by
``--teleop.robot_id`` (= the robot's ``--robot.id``) when it first acts.
"""

from __future__ import annotations

from lerobot.robots.robot import Robot

# Typed as LeRobot's Robot, not the sim robot's class, so that this module imports nothing of the robot
# that imports it.
_CONNECTED: dict[str | None, Robot] = {}


def register(robot: Robot) -> None:
    """Add a connected robot; refuses a second connected robot with the same id."""
    other = _CONNECTED.get(robot.id)
    if other is not None and other is not robot:
        raise ValueError(
            f"a caat_tactile_sim robot with id {robot.id!r} is already connected in this process: give each "
            "robot its own --robot.id."
        )
    _CONNECTED[robot.id] = robot


def unregister(robot: Robot) -> None:
    if _CONNECTED.get(robot.id) is robot:
        del _CONNECTED[robot.id]


def connected_robot(robot_id: str | None = None) -> Robot:
    """The connected robot with ``robot_id``; with None, the only connected one.

    Raises:
        LookupError: no such robot is connected (or, with None, not exactly one is).
    """
    if robot_id is not None:
        if robot_id not in _CONNECTED:
            raise LookupError(
                f"no caat_tactile_sim robot with id {robot_id!r} is connected in this process (connected: "
                f"{sorted(map(str, _CONNECTED))}). Set --teleop.robot_id to the robot's --robot.id."
            )
        return _CONNECTED[robot_id]
    if len(_CONNECTED) != 1:
        raise LookupError(
            f"{len(_CONNECTED)} caat_tactile_sim robots are connected in this process "
            f"({sorted(map(str, _CONNECTED))}): the caat_tactile_expert teleoperator drives the one connected "
            "--robot.type=caat_tactile_sim; with several, name it with --teleop.robot_id."
        )
    return next(iter(_CONNECTED.values()))
