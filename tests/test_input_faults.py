"""Property test: faulty inputs end in finite actions or a clear error naming the key, never silent garbage.

A seeded generator (``numpy.random.default_rng``; ``hypothesis`` is not a dependency) mutates valid inputs of
the three tiny backbones: missing / extra keys, wrong channels, spatial sizes, batch dims, state lengths,
dtypes, value ranges, NaN / inf, empty tensors and non-tensor values. Two paths per case:

- ``raw``: the raw observation -> the backbone's real preprocessor -> ``select_action`` -> postprocessor;
- ``processed``: a valid preprocessed batch, mutated -> ``select_action`` directly.

Every case ends as ``finite actions`` (shape (B, action_dim), all finite), ``clear error`` (the message names
the mutated key) or ``FAILURE`` (anything else, including finite actions from an input that cannot be
valid, such as NaN or a state of the wrong length). The outcome table is printed at the end of the module.
"""

from __future__ import annotations

import contextlib
import math
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pytest
import torch
from caat_test_utils import ACTION_DIM, CAM_SIZE, CAMERA_KEY, STATE_DIM, TACTILE_KEYS, TACTILE_SIZE
from lerobot.configs.types import FeatureType
from lerobot.utils.constants import ACTION, OBS_LANGUAGE_TOKENS, OBS_STATE

OK, ERROR, ANY = "finite actions", "clear error", "either"
FAILURE = "FAILURE"
SEED = 13
# Cases per mutation spec and path (each draws its own batch layout and values).
DRAWS = 1

IMAGE_KEYS = [CAMERA_KEY, *TACTILE_KEYS]
ALL_KEYS = [*IMAGE_KEYS, OBS_STATE]


# ---------------------------------------------------------------------------------------------
# Backbones: tiny policies with their real processors and synthetic dataset stats
# ---------------------------------------------------------------------------------------------
def stats_for(config) -> dict[str, dict[str, torch.Tensor]]:
    """Every statistic any normalisation mode reads (ImageNet for cameras, unit ones for state/action)."""

    def entry(shape, mean: torch.Tensor, std: torch.Tensor) -> dict[str, torch.Tensor]:
        mean, std = mean.expand(shape).clone(), std.expand(shape).clone()
        lo, hi = mean - 3 * std, mean + 3 * std
        return {"mean": mean, "std": std, "min": lo, "max": hi, "q01": lo, "q99": hi, "q10": lo, "q90": hi}

    stats = {}
    for key, ft in config.input_features.items():
        if ft.type is FeatureType.VISUAL:
            shape = (ft.shape[0], 1, 1)
            stats[key] = entry(
                shape,
                torch.tensor([0.485, 0.456, 0.406]).view(3, 1, 1),
                torch.tensor([0.229, 0.224, 0.225]).view(3, 1, 1),
            )
        else:
            stats[key] = entry(ft.shape, torch.zeros(()), torch.ones(()))
    stats[ACTION] = entry((ACTION_DIM,), torch.zeros(()), torch.ones(()))
    return stats


@dataclass
class Backbone:
    name: str
    policy: Any
    pre: Callable
    post: Callable
    # Raw observations carry the task string (pi0 tokenises it).
    task: bool = False


def build(name: str, tokenizer) -> Backbone:
    if name == "caat_act":
        from test_caat_act import make_policy

        from lerobot_caat.policies.caat_act.processor_caat_act import make_caat_act_pre_post_processors

        policy = make_policy()
        pre, post = make_caat_act_pre_post_processors(policy.config, stats_for(policy.config))
        return Backbone(name, policy.eval(), pre, post)
    if name == "caat_diffusion":
        from caat_diffusion_test_utils import tiny_config

        from lerobot_caat.policies.caat_diffusion.modeling_caat_diffusion import CAATDiffusionPolicy
        from lerobot_caat.policies.caat_diffusion.processor_caat_diffusion import (
            make_caat_diffusion_pre_post_processors,
        )

        torch.manual_seed(0)
        policy = CAATDiffusionPolicy(tiny_config(num_train_timesteps=4))
        pre, post = make_caat_diffusion_pre_post_processors(policy.config, stats_for(policy.config))
        return Backbone(name, policy.eval(), pre, post)
    from caat_pi0_test_utils import tiny_caat_config

    from lerobot_caat.policies.caat_pi0.modeling_caat_pi0 import CAATPI0Policy
    from lerobot_caat.policies.caat_pi0.processor_caat_pi0 import make_caat_pi0_pre_post_processors

    torch.manual_seed(0)
    policy = CAATPI0Policy(tiny_caat_config(tokenizer))
    pre, post = make_caat_pi0_pre_post_processors(policy.config, stats_for(policy.config))
    return Backbone(name, policy.eval(), pre, post, task=True)


def valid_raw(rng: np.random.Generator, batch: int | None, task: bool) -> dict[str, Any]:
    """A raw observation as an env gives it after LeRobot's ``preprocess_observation`` (CHW floats in [0, 1]);
    ``batch=None``: unbatched (the preprocessor adds the batch dim)."""
    lead = () if batch is None else (batch,)

    def rand(*shape: int) -> torch.Tensor:
        return torch.from_numpy(rng.random((*lead, *shape), dtype=np.float32))

    obs: dict[str, Any] = {
        CAMERA_KEY: rand(3, CAM_SIZE, CAM_SIZE),
        OBS_STATE: torch.from_numpy(rng.normal(size=(*lead, STATE_DIM)).astype(np.float32)),
    }
    for key in TACTILE_KEYS:
        frame = torch.full((*lead, 3, TACTILE_SIZE, TACTILE_SIZE), 0.4)
        frame[..., 4:10, 4:10] = rand(3, 6, 6)  # a contact blob, so masking keeps some tokens
        obs[key] = frame
    if task:
        obs["task"] = "lift the bottle" if batch is None else ["lift the bottle"] * batch
    return obs


# ---------------------------------------------------------------------------------------------
# Mutations
# ---------------------------------------------------------------------------------------------
@dataclass
class Ctx:
    rng: np.random.Generator
    path: str  # "raw" or "processed"
    backbone: str


@dataclass
class Mutation:
    kind: str
    key: str
    # obs -> None, mutating in place (keys may be added or deleted).
    apply: Callable[[dict, Ctx], None]
    # OK: must give finite actions; ERROR: must be refused naming a key of `names`; ANY: either.
    expect: str | Callable[[Ctx], str]
    # The batch layout the case needs: "any" (drawn), "batched" (B in {1, 2}), "batched2" (B = 2).
    layout: str = "any"
    names: list[str] = field(default_factory=list)
    paths: tuple[str, ...] = ("raw", "processed")

    def expected(self, ctx: Ctx) -> str:
        return self.expect(ctx) if callable(self.expect) else self.expect

    @property
    def label(self) -> str:
        return f"{self.kind}[{self.key}]"


def set_value(key: str, make: Callable[[Any, Ctx], Any]) -> Callable[[dict, Ctx], None]:
    def apply(obs: dict, ctx: Ctx) -> None:
        obs[key] = make(obs[key], ctx)

    return apply


def image_like(value: torch.Tensor, ctx: Ctx, c: int | None = None, hw: tuple[int, int] | None = None):
    c = value.shape[-3] if c is None else c
    h, w = value.shape[-2:] if hw is None else hw
    return torch.from_numpy(ctx.rng.random((*value.shape[:-3], c, h, w), dtype=np.float32))


def other_size(ctx: Ctx, current: int) -> tuple[int, int]:
    sizes = [s for s in (8, 12, 20, 24, 40, 48) if s != current]
    return int(ctx.rng.choice(sizes)), int(ctx.rng.choice(sizes))


def poke(value: torch.Tensor, ctx: Ctx, what: float) -> torch.Tensor:
    """``value`` with one random element set to ``what``."""
    out = value.clone()
    flat = out.view(-1)
    flat[int(ctx.rng.integers(flat.numel()))] = what
    return out


def to_dtype(value: torch.Tensor, dtype: torch.dtype, image: bool) -> torch.Tensor:
    if dtype is torch.bool:
        return value > 0.5
    if dtype in (torch.uint8, torch.int64):
        scaled = value.clamp(0, 1) * 255 if image else value
        return scaled.round().to(dtype)
    return value.to(dtype)


def mutations() -> list[Mutation]:
    specs: list[Mutation] = []
    add = specs.append

    # Missing keys: every expected input is required (pi0 tolerates missing cameras only when one is left).
    for key in ALL_KEYS:
        add(Mutation("missing", key, lambda obs, ctx, k=key: obs.pop(k), ERROR))
    add(
        Mutation(
            "missing",
            OBS_LANGUAGE_TOKENS,
            lambda obs, ctx: obs.pop(OBS_LANGUAGE_TOKENS, None),
            lambda ctx: ERROR if ctx.backbone == "caat_pi0" else OK,
            paths=("processed",),
        )
    )

    # Extra keys are ignored.
    def extra(key: str, make: Callable[[dict, Ctx], Any]) -> Mutation:
        def apply(obs: dict, ctx: Ctx) -> None:
            obs[key] = make(obs, ctx)

        return Mutation("extra key", key, apply, OK)

    add(extra("observation.images.unknown", lambda obs, ctx: image_like(obs[CAMERA_KEY], ctx)))
    add(extra("observation.images.tactile_extra", lambda obs, ctx: image_like(obs[TACTILE_KEYS[0]], ctx)))
    add(extra("observation.velocity", lambda obs, ctx: torch.randn(*obs[OBS_STATE].shape[:-1], 3)))
    add(extra("debug_info", lambda obs, ctx: None))

    # Channels: count and layout (channel-last frames are a common mistake).
    for key in IMAGE_KEYS:
        for c in (1, 4):
            add(Mutation("channels", key, set_value(key, lambda v, ctx, c=c: image_like(v, ctx, c=c)), ERROR))
        add(Mutation("channels last", key, set_value(key, lambda v, ctx: v.movedim(-3, -1)), ERROR))

    # Spatial size. Raw tactile frames are resized by the tactile step; processed ones must match the
    # configured tactile size. Cameras: per backbone (ACT and pi0 handle any size, diffusion does not).
    for key in IMAGE_KEYS:

        def resized(v, ctx):
            return image_like(v, ctx, hw=other_size(ctx, v.shape[-1]))

        def expect(ctx, tactile=key in TACTILE_KEYS):
            if tactile:
                return OK if ctx.path == "raw" else ERROR
            return ANY

        add(Mutation("spatial size", key, set_value(key, resized), expect))

    # Batch dims: extra, missing, inconsistent across keys.
    for key in ALL_KEYS:
        # On a batched observation: an unbatched raw one with one key unsqueezed is a valid batch of 1.
        add(
            Mutation(
                "extra batch dim", key, set_value(key, lambda v, ctx: v.unsqueeze(0)), ERROR, layout="batched"
            )
        )
        add(Mutation("missing batch dim", key, set_value(key, lambda v, ctx: v[0]), ERROR, layout="batched2"))
        add(
            Mutation(
                "batch mismatch",
                key,
                set_value(key, lambda v, ctx: torch.cat([v, v[:1]])),
                ERROR,
                layout="batched",
            )
        )
    add(
        Mutation(
            "missing batch dim",
            "all keys",
            lambda obs, ctx: obs.update({k: obs[k][0] for k in ALL_KEYS}),
            lambda ctx: OK if ctx.path == "raw" else ERROR,  # the raw path adds it
            layout="batched",
            names=ALL_KEYS,
            paths=("processed",),
        )
    )

    # State length and rank.
    for d in (1, STATE_DIM - 1, STATE_DIM + 1, 2 * STATE_DIM):
        add(
            Mutation(
                "state length",
                OBS_STATE,
                set_value(OBS_STATE, lambda v, ctx, d=d: torch.randn(*v.shape[:-1], d)),
                ERROR,
            )
        )
    add(Mutation("state rank", OBS_STATE, set_value(OBS_STATE, lambda v, ctx: v.unsqueeze(-1)), ERROR))

    # Dtypes. uint8 tactile frames are documented input (scaled by 1/255); other integer or bool images,
    # and a non-float state, are refused; other float precisions may be accepted.
    for key in ALL_KEYS:
        for dtype in (torch.uint8, torch.int64, torch.float16, torch.float64, torch.bool):

            def expect(ctx, dtype=dtype, key=key):
                if dtype.is_floating_point:
                    return ANY
                if dtype is torch.uint8 and key in TACTILE_KEYS and ctx.path == "raw":
                    return OK
                return ANY if dtype is torch.uint8 and key in TACTILE_KEYS else ERROR

            make = lambda v, ctx, dtype=dtype, key=key: to_dtype(v, dtype, key != OBS_STATE)  # noqa: E731
            add(Mutation(f"dtype {str(dtype).removeprefix('torch.')}", key, set_value(key, make), expect))

    # Value ranges: finite values are the model's business; either outcome is fine, but never NaN actions.
    ranges = {
        "0..255 floats": lambda v, ctx: v * 255.0,
        "negative": lambda v, ctx: -v.abs() - 0.5,
        "huge 1e30": lambda v, ctx: v * 1e30 + 1e30,
        "large 1e6": lambda v, ctx: v * 1e6,
    }
    for key in ALL_KEYS:
        for name, make in ranges.items():
            add(Mutation(f"range {name}", key, set_value(key, make), ANY))

    # Non-finite values anywhere.
    for key in ALL_KEYS:
        for name, what in (("NaN", math.nan), ("+inf", math.inf), ("-inf", -math.inf)):
            add(Mutation(name, key, set_value(key, lambda v, ctx, w=what: poke(v, ctx, w)), ERROR))

    # Empty tensors.
    for key in ALL_KEYS:
        add(Mutation("empty batch", key, set_value(key, lambda v, ctx: v[:0]), ERROR, layout="batched"))
        if key == OBS_STATE:
            add(Mutation("empty dims", key, set_value(key, lambda v, ctx: v[..., :0]), ERROR))
        else:
            add(Mutation("empty dims", key, set_value(key, lambda v, ctx: v[..., :0, :0]), ERROR))
    add(
        Mutation(
            "empty batch",
            "all keys",
            lambda obs, ctx: obs.update({k: obs[k][:0] for k in ALL_KEYS}),
            ERROR,
            layout="batched",
            names=ALL_KEYS,
        )
    )

    # Non-tensor values.
    for key in ALL_KEYS:
        add(Mutation("numpy array", key, set_value(key, lambda v, ctx: v.numpy()), ANY))
        add(Mutation("list", key, set_value(key, lambda v, ctx: v.tolist()), ERROR))
        add(Mutation("None", key, set_value(key, lambda v, ctx: None), ERROR))
        add(Mutation("python float", key, set_value(key, lambda v, ctx: 0.5), ERROR))
    return specs


# ---------------------------------------------------------------------------------------------
# Running and classifying
# ---------------------------------------------------------------------------------------------
@dataclass
class Case:
    backbone: str
    path: str
    mutation: Mutation
    outcome: str = ""
    detail: str = ""


def batch_size_of(obs: dict) -> int:
    state = obs.get(OBS_STATE)
    if isinstance(state, torch.Tensor) and state.ndim >= 1:
        return 1 if state.ndim == 1 else state.shape[0]
    camera = obs.get(CAMERA_KEY)
    if isinstance(camera, torch.Tensor) and camera.ndim >= 3:
        return 1 if camera.ndim == 3 else camera.shape[0]
    return 1


def run_case(bb: Backbone, case: Case, ctx: Ctx) -> None:
    mut = case.mutation
    layout = mut.layout
    if layout == "any":
        batch = [None, 1, 2][int(ctx.rng.integers(3))] if ctx.path == "raw" else int(ctx.rng.integers(1, 3))
    else:
        batch = 2 if layout == "batched2" else int(ctx.rng.integers(1, 3))
    obs = valid_raw(ctx.rng, batch, bb.task)
    bb.policy.reset()
    if ctx.path == "processed":
        obs = bb.pre(obs)
    expected_b = batch or 1
    mut.apply(obs, ctx)
    expect = mut.expected(ctx)
    names = mut.names or [mut.key]
    torch.manual_seed(0)
    try:
        if ctx.path == "raw":
            actions = bb.post(bb.policy.select_action(bb.pre(obs)))
        else:
            actions = bb.policy.select_action(obs)
    except Exception as e:  # noqa: BLE001 - every exception is classified
        text = f"{type(e).__name__}: {e}"
        case.detail = text[:300]
        if expect == OK:
            case.outcome, case.detail = FAILURE, f"refused a valid input: {case.detail}"
        elif any(n in str(e) for n in names):
            case.outcome = ERROR
        else:
            case.outcome, case.detail = FAILURE, f"error does not name {names}: {case.detail}"
        return
    shape_ok = isinstance(actions, torch.Tensor) and tuple(actions.shape) == (expected_b, ACTION_DIM)
    finite = shape_ok and bool(torch.isfinite(actions).all())
    if not shape_ok:
        got = tuple(actions.shape) if isinstance(actions, torch.Tensor) else type(actions).__name__
        case.outcome, case.detail = FAILURE, f"actions {got}, expected {(expected_b, ACTION_DIM)}"
    elif not finite:
        case.outcome, case.detail = FAILURE, "non-finite actions"
    elif expect == ERROR:
        case.outcome, case.detail = FAILURE, "accepted an invalid input (silent garbage)"
    else:
        case.outcome = OK


def reference_actions(bb: Backbone) -> torch.Tensor:
    """Actions for one fixed valid observation (a fresh episode, fixed noise)."""
    bb.policy.reset()
    torch.manual_seed(0)
    return bb.post(bb.policy.select_action(bb.pre(valid_raw(np.random.default_rng(0), 1, bb.task))))


def table(cases: list[Case]) -> str:
    outcomes = [OK, ERROR, FAILURE]
    lines = [f"{len(cases)} input-fault cases", ""]
    by_backbone: dict[str, Counter] = {}
    for c in cases:
        by_backbone.setdefault(f"{c.backbone} / {c.path}", Counter())[c.outcome] += 1
    width = max(len(k) for k in [*by_backbone, "backbone / path"])
    header = f"{'backbone / path':<{width}} | " + " | ".join(f"{o:>14}" for o in outcomes)
    lines += [header, "-" * len(header)]
    for name, counts in by_backbone.items():
        lines.append(f"{name:<{width}} | " + " | ".join(f"{counts[o]:>14}" for o in outcomes))
    by_kind: dict[str, Counter] = {}
    for c in cases:
        by_kind.setdefault(c.mutation.kind, Counter())[c.outcome] += 1
    width = max(len(k) for k in [*by_kind, "mutation kind"])
    header = f"{'mutation kind':<{width}} | " + " | ".join(f"{o:>14}" for o in outcomes)
    lines += ["", header, "-" * len(header)]
    for kind, counts in by_kind.items():
        lines.append(f"{kind:<{width}} | " + " | ".join(f"{counts[o]:>14}" for o in outcomes))
    return "\n".join(lines)


@pytest.fixture(scope="module")
def all_cases(request) -> list[Case]:
    cases: list[Case] = []
    yield cases
    if cases:  # the combined table, also without `-s`
        text = table(cases)
        capture = request.config.pluginmanager.getplugin("capturemanager")
        with capture.global_and_fixture_disabled() if capture else contextlib.nullcontext():
            print(f"\n{'-' * 30} input faults {'-' * 30}\n{text}")


@pytest.mark.parametrize("name", ["caat_act", "caat_diffusion", "caat_pi0"])
def test_faulty_inputs_end_in_finite_actions_or_a_clear_error(name, all_cases, request):
    tokenizer = request.getfixturevalue("tokenizer") if name == "caat_pi0" else None
    bb = build(name, tokenizer)
    before = reference_actions(bb)
    assert before.shape == (1, ACTION_DIM) and torch.isfinite(before).all()
    rng = np.random.default_rng([SEED, ["caat_act", "caat_diffusion", "caat_pi0"].index(name)])
    cases = []
    for mut in mutations():
        for path in mut.paths:
            for _ in range(DRAWS):
                case = Case(name, path, mut)
                run_case(bb, case, Ctx(rng, path, name))
                cases.append(case)
    all_cases.extend(cases)
    # A refused (or accepted) fault leaves no trace: the same valid observation gives the same actions.
    after = reference_actions(bb)
    failures = [c for c in cases if c.outcome == FAILURE]
    report = table(cases)
    listing = "\n".join(f"  {c.path:>9} {c.mutation.label}: {c.detail}" for c in failures)
    assert not failures, f"{len(failures)} FAILURE cases:\n{listing}\n\n{report}"
    torch.testing.assert_close(after, before, msg=lambda m: f"state left behind by faulty inputs: {m}")
    print(f"\n{name}:\n{report}")
