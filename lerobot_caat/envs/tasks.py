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

from lerobot_caat.envs.task_base import Expert, TactileTask, TaskEnv
from lerobot_caat.envs.tasks_insert import InsertTubeTask
from lerobot_caat.envs.tasks_key import PullOutKeyTask
from lerobot_caat.envs.tasks_lift import LiftBottleTask, LiftCanTask
from lerobot_caat.envs.tasks_shelf import PutBottleInShelfTask

TASKS: dict[str, type[TactileTask]] = {
    t.name: t for t in (LiftBottleTask, LiftCanTask, InsertTubeTask, PutBottleInShelfTask, PullOutKeyTask)
}


def make_task(name: str) -> TactileTask:
    """Instantiate a task by its gym-style name."""
    if name not in TASKS:
        raise ValueError(f"Unknown caat_tactile task {name!r}. Valid tasks: {sorted(TASKS)}.")
    return TASKS[name]()


def make_expert(env: TaskEnv, seed: int, touch_blind: bool = False) -> Expert:
    """Scripted expert for ``env`` (an unwrapped ``CaatTactileEnv``) after ``env.reset``."""
    return env.task_spec.make_expert(seed, touch_blind)
