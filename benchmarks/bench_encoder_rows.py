"""Alternatives for caat_act's real-row encoder, timed on the encoder inputs of real training batches.

After packing, the transformer encoder holds the ~11 camera / proprio tokens of every sample plus its kept
tactile tokens; ``encode_real_tokens`` runs the per-token layers on the real rows and one attention call per
layer over the padded layout (padding masked as keys). Out of contact a sample keeps no tactile token, so a
batch is bimodal (most samples 11 tokens long, the rest 60-120) and the padded attention computes mostly
padding. This script captures the encoder's real-row inputs of ``--batches`` real training batches (the
policy built as ``lerobot-train`` builds it) and times forward + backward of the encoder on them for:

- ``padded attention``: today's ``encode_real_tokens``;
- ``attention by length``: the same layers, the attention split into two groups of samples (short / long,
  the split that minimises the summed squared widths), each cut to its own width; exact;
- ``torch.compile``: ``torch.compile(encode_real_tokens, dynamic=True)`` (inductor, C++ on CPU); the compile
  time is printed, not timed.

    python benchmarks/bench_encoder_rows.py --dataset-root outputs/bench/data/LiftBottle-v0_150ep_seed0 \\
        --config configs/caat_act_cpu.json [--batch 16] [--batches 6] [--rounds 10] [--no-compile]
"""

from __future__ import annotations

import functools
import statistics
import time

import torch
import torch.nn.functional as F  # noqa: N812
from bench_tactile_cost import draw_batches
from lerobot.datasets.factory import resolve_delta_timestamps
from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata
from policy_setup import argument_parser, build, policy_fields
from timing import run_interleaved, timed
from torch import Tensor

import lerobot_caat.policies.caat_act.modeling_caat_act as caat_act_modeling
from lerobot_caat.core.token_packing import TokenRows, project_rows

Captured = tuple[Tensor, Tensor, TokenRows]


def capture_encoder_inputs(policy, batches: list[dict]) -> list[Captured]:
    """The (rows, positions, TokenRows) that ``encode_real_tokens`` receives on each batch."""
    captured: list[Captured] = []
    original = caat_act_modeling.encode_real_tokens

    def recording(encoder, x, pos_embed, rows):
        captured.append((x.detach().clone(), pos_embed.detach().clone(), rows))
        return original(encoder, x, pos_embed, rows)

    caat_act_modeling.encode_real_tokens = recording
    try:
        policy.train()
        with torch.no_grad():
            for batch in batches:
                policy.forward(dict(batch))
    finally:
        caat_act_modeling.encode_real_tokens = original
    return captured


def length_groups(rows: TokenRows) -> list[tuple[Tensor, int, Tensor | None]]:
    """Two groups of samples (short, long) with their width and key mask (None where no padding remains)."""
    bsz = rows.shape[0]
    allowed = rows.allowed_keys  # (B, 1, 1, L)
    counts = allowed.reshape(bsz, -1).sum(1)
    order = torch.argsort(counts, stable=True)
    widths = counts[order].tolist()
    split = min(range(1, bsz + 1), key=lambda s: s * widths[s - 1] ** 2 + (bsz - s) * widths[-1] ** 2)
    groups = []
    for index, width in ((order[:split], widths[split - 1]), (order[split:], widths[-1])):
        if len(index):
            mask = allowed[index][..., :width]
            groups.append((index, width, None if bool(mask.all()) else mask))
    return groups


def self_attention_by_length(attn, x: Tensor, qk: Tensor, rows: TokenRows) -> Tensor:
    """``row_self_attention`` with the attention run per group of :func:`length_groups` (no dropout: the
    bench preset's attention dropout is applied to the weights, not needed for timing)."""
    q, k = project_rows(attn, qk, "qk", rows)
    (v,) = project_rows(attn, x, "v", rows)
    length = q.shape[2]
    outs, order = [], []
    for index, width, mask in length_groups(rows):
        out = F.scaled_dot_product_attention(
            q[index, :, :width], k[index, :, :width], v[index, :, :width], attn_mask=mask
        )
        outs.append(F.pad(out, (0, 0, 0, length - width)))
        order.append(index)
    out = torch.cat(outs)[torch.argsort(torch.cat(order))]
    out = rows.gather(out.transpose(1, 2).flatten(2))
    return F.linear(out, attn.out_proj.weight, attn.out_proj.bias)


def encode_by_length(encoder, x: Tensor, pos_embed: Tensor, rows: TokenRows) -> Tensor:
    original = caat_act_modeling.row_self_attention
    caat_act_modeling.row_self_attention = self_attention_by_length
    try:
        return caat_act_modeling.encode_real_tokens(encoder, x, pos_embed, rows)
    finally:
        caat_act_modeling.row_self_attention = original


def forward_backward(encode, encoder, captured: list[Captured], counter: list[int]) -> Tensor:
    x, pos, rows = captured[counter[0] % len(captured)]
    counter[0] += 1
    x = x.clone().requires_grad_(True)
    out = encode(encoder, x, pos, rows)
    out.square().mean().backward()
    return out


def main() -> None:
    ap = argument_parser(__doc__)
    ap.add_argument("--batches", type=int, default=6)
    ap.add_argument("--rounds", type=int, default=10)
    ap.add_argument("--no-compile", action="store_true")
    args = ap.parse_args()

    meta = LeRobotDatasetMetadata("local/bench", root=args.dataset_root)
    torch.manual_seed(0)
    cfg, policy, pre = build({**policy_fields(args.config, args.set), "fusion": "caat"}, meta, "cpu")
    ds = LeRobotDataset(
        "local/bench", root=args.dataset_root, delta_timestamps=resolve_delta_timestamps(cfg, meta)
    )
    batches = [pre(dict(b)) for b in draw_batches(ds, args.batch, args.batches, seed=0)]
    captured = capture_encoder_inputs(policy, batches)
    if not captured:
        raise SystemExit("no batch had padding: the real-row encoder was never called")
    encoder = policy.model.encoder
    encoder.eval()  # no dropout, so that every variant computes the same function
    widths = [rows.shape[1] for _, _, rows in captured]
    real = [int(rows.index.numel()) for _, _, rows in captured]
    print(
        f"{len(captured)} batches of {args.batch}: padded width {statistics.median(widths)} tokens, "
        f"{statistics.mean(r / (args.batch * w) for r, w in zip(real, widths, strict=True)):.2f} of the "
        "padded layout real"
    )
    variants = {
        "padded attention": caat_act_modeling.encode_real_tokens,
        "attention by length": encode_by_length,
    }
    if not args.no_compile:
        compiled = torch.compile(caat_act_modeling.encode_real_tokens, dynamic=True)
        start = time.perf_counter()
        for i in range(len(captured)):
            forward_backward(compiled, encoder, captured, [i])
        print(f"torch.compile: first pass over the batches (compiling) {time.perf_counter() - start:.0f} s")
        variants["torch.compile"] = compiled

    reference = [caat_act_modeling.encode_real_tokens(encoder, x, p, r).detach() for x, p, r in captured]
    for name, encode in variants.items():
        err = max(
            float((encode(encoder, x, p, r).detach() - ref).abs().max())
            for (x, p, r), ref in zip(captured, reference, strict=True)
        )
        print(f"{name}: max |output - padded attention's| = {err:.1e}")
    timers = {
        name: timed(functools.partial(forward_backward, encode, encoder, captured, [0]))
        for name, encode in variants.items()
    }
    samples = run_interleaved(timers, args.rounds * len(captured), args.warmup)
    base = statistics.median(samples["padded attention"])
    print(f"\nthreads {torch.get_num_threads()} | {args.config} {' '.join(args.set)} | batch {args.batch}")
    print("| encoder forward + backward | ms (median) | vs padded attention |\n|---|---:|---:|")
    for name, values in samples.items():
        med = statistics.median(values)
        print(f"| {name} | {med * 1000:.1f} | {med / base:.2f} |")


if __name__ == "__main__":
    main()
