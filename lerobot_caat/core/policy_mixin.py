"""Policy-level CAAT plumbing shared by the three backbones' ``*Policy`` classes.

A CAAT policy is ``class CAATACTPolicy(CAATPolicyMixin, ACTPolicy)``. The mixin gathers the tactile
inputs of a batch, resolves their references (see :mod:`.reference`), computes the contact loss and
metrics, reports which weights a checkpoint lacked, records attention for visualisation on demand, and
keeps the optional weight average (``ema_decay``, :mod:`.weight_average`).
"""

from __future__ import annotations

import contextlib
import logging
from collections.abc import Iterable, Iterator
from dataclasses import dataclass

import torch
from safetensors.torch import load_model as load_model_as_safetensor
from torch import Tensor

from lerobot_caat.core.checkpoint_loading import building_from_checkpoint
from lerobot_caat.core.constants import TACTILE_PREPARED_KEY, reference_key
from lerobot_caat.core.contact_detector import (
    RunningRate,
    contact_loss_and_accuracy,
    detector_contact_at_reference,
    detector_on_labelled_contact,
)
from lerobot_caat.core.input_checks import check_inputs, policy_input_specs
from lerobot_caat.core.model_card import CARD_TAGS, caat_card_sections, find_eval_results, with_caat_sections
from lerobot_caat.core.reference import EpisodeReference, EpisodeReferenceCache
from lerobot_caat.core.tactile_images import batch_tactile_frame, check_tactile_frame, tactile_transform
from lerobot_caat.core.tactile_inputs import FormedEpisodeReferenceCache, TactileInputForming
from lerobot_caat.core.tactile_tokenizer import CAATModule, TactileTokens
from lerobot_caat.core.weight_average import WeightAverage

logger = logging.getLogger(__name__)

# Every CAAT module hangs under an attribute named `caat` (e.g. `model.caat.encoder`).
CAAT_MODULE_NAME = "caat"
# The policy attribute (and state-dict prefix) of the weight average.
WEIGHT_AVERAGE_NAME = "weight_average"
# Training samples at an episode's first frame compared with their reference before the check stops.
_FIRST_FRAMES_TO_CHECK = 16


@dataclass
class TactileInputs:
    """Tactile frames of one batch, ready for :meth:`CAATModule.tokenize`."""

    # (B, S, C, H, W) processed current frames (or (B, T, S, C, H, W) with observation history).
    tactile: Tensor
    # Same shape as `tactile`: processed no-contact references.
    reference: Tensor
    # Contact labels from `contact_label_key`, if the batch has them.
    labels: Tensor | None
    # True when the reference is the episode capture of inference (first frame after reset()).
    from_episode: bool = False
    # (B,) dataset index of each sample's current frame (LeRobot's batch key "index"; None at inference):
    # the key of `cache_tactile_features`.
    frame_index: Tensor | None = None


@dataclass
class CAATHandoff:
    """What a CAAT policy hands its model for one call, and what the model hands back.

    LeRobot's model call signatures carry no tactile inputs, so the policy puts them here (the model's
    attribute ``caat_handoff``) for the duration of one call (:meth:`CAATPolicyMixin.tactile_handoff`).
    """

    # Set by the policy: this call's tactile frames, references and labels.
    inputs: TactileInputs | None = None
    # Set by the policy under `capture_attention()`: the record the model fills, else None.
    record: dict | None = None
    # Set by the model: the tactile tokens it computed (for the contact loss and the metrics).
    tokens: TactileTokens | None = None

    def require_inputs(self) -> TactileInputs:
        if self.inputs is None:
            raise RuntimeError(
                "the CAAT model was called without tactile inputs: call it through its policy "
                "(`forward` / `predict_action_chunk`), which hands them over with `tactile_handoff`."
            )
        return self.inputs

    def clear(self) -> None:
        self.inputs = self.record = self.tokens = None


def record_tactile_state(record: dict, tokens: TactileTokens, **extra) -> None:
    """Write what every backbone records about touch (masks, similarities, contact) plus ``extra``."""
    record.update(
        keep=tokens.keep.detach(),
        similarity=tokens.similarity.detach(),
        contact=tokens.contact.detach(),
        contact_prob=torch.sigmoid(tokens.contact_logits).detach(),
        **extra,
    )


class CAATPolicyMixin:
    """Mixed in front of a LeRobot policy class whose model owns a ``caat`` :class:`CAATModule` and a
    :class:`CAATHandoff` (attribute ``caat_handoff``)."""

    def _init_caat_state(self) -> None:
        self._episode_reference = EpisodeReference()
        self._reference_cache: EpisodeReferenceCache | None = None
        self.record_attention = False
        self.last_attention: dict | None = None
        self._first_frames_checked = 0
        # Training without recorded contact labels: the rule deriving them (built at the first such batch).
        self._contact_label_rule = None
        self._contact_label_source_set = False
        self._detector_on_contact = RunningRate()
        # Built last, from the finished model's parameters.
        decay = getattr(self.config, "ema_decay", None)
        self.weight_average = None if decay is None else WeightAverage(self, decay)

    def reset_tactile_reference(self) -> None:
        """Forget the episode's reference: the next observation becomes T_ref (first_frame mode)."""
        self._episode_reference.reset()

    def train(self, mode: bool = True):
        """``nn.Module.train``, skipped when every submodule already is in ``mode``.

        LeRobot's ``select_action`` and ``predict_action_chunk`` call ``self.eval()`` on every call; walking
        the ~150-170 modules of the CPU preset to set a flag they already hold costs 0.3-0.4 ms each time
        (docs/benchmarks.md, "Mode switches at inference"), as much as the rest of a batch-1 step between
        chunks. Exact: the backbones' ``train`` overrides (ours, LeRobot's PI0) only set ``training`` flags.
        """
        if all(module.training == mode for module in self.modules()):
            return self
        super().train(mode)
        # With a weight average, eval mode runs on the averages and train mode on the raw weights.
        if getattr(self, WEIGHT_AVERAGE_NAME, None) is not None:
            (self.weight_average.swap_out if mode else self.weight_average.swap_in)(self)
        return self

    def update(self) -> None:
        """LeRobot's post-optimizer-step hook (``lerobot-train`` calls it after every step when a policy has
        it): one step of the weight average, if ``ema_decay`` is set."""
        if self.weight_average is not None:
            self.weight_average.update(self)

    # ------------------------------------------------------------------------------------------
    # Inputs
    # ------------------------------------------------------------------------------------------
    def ensure_tactile_prepared(self, batch: dict[str, Tensor]) -> dict[str, Tensor]:
        """Apply the tactile transform here if the ``caat_tactile_processor`` step did not run.

        That happens when LeRobot loads the processors saved with a stock checkpoint (e.g. fine-tuning from
        ``lerobot/pi0_base`` or a stock ACT run): they lack the tactile step. Raw frames are then validated
        and prepared exactly as the step would (``first_frame`` references only: recorded-key and
        blank-image references need the step). Returns ``batch`` (a marked copy when it prepared frames).
        """
        if TACTILE_PREPARED_KEY in batch or not self.config.has_tactile:
            return batch
        if self.config.reference_mode != "first_frame":
            raise KeyError(
                f"reference_mode={self.config.reference_mode!r} needs the `caat_tactile_processor` step in the "
                "preprocessor, but the batch did not go through it (processors from a stock checkpoint?)."
            )
        if TactileInputForming.from_config(self.config).active:
            raise KeyError(
                f"tactile sensors {self.config.tactile_sensor_keys} come from `observation.state` columns or are "
                "windows: they need the `caat_tactile_inputs_processor` and `caat_tactile_processor` steps in the "
                "preprocessor, but the batch did not go through them (use the policy's own preprocessor)."
            )
        if not getattr(self, "_warned_unprepared", False):
            logger.warning(
                "Tactile frames did not go through the `caat_tactile_processor` step (processors from a stock "
                "checkpoint?); %s applies the same tactile transform itself.",
                type(self).__name__,
            )
            self._warned_unprepared = True
        batch = self._raw_float_frames(batch)
        prepare = tactile_transform(self.config)
        for key in self.config.tactile_sensor_keys:
            if key in batch:
                check_tactile_frame(key, batch[key], self.config.tactile_channels)
                batch[key] = prepare(batch[key])
        batch[TACTILE_PREPARED_KEY] = torch.ones((), dtype=torch.bool)
        return batch

    def _raw_float_frames(self, batch: dict[str, Tensor]) -> dict[str, Tensor]:
        """A shallow copy of ``batch`` whose raw float arrays are (B, ..., C, H, W) frames, as the tactile step
        makes them (:func:`batch_tactile_frame`); image frames unchanged."""
        batch = dict(batch)
        config = self.config
        if config.tactile_float:
            for key in config.tactile_sensor_keys:
                if isinstance(batch.get(key), Tensor):
                    batch[key] = batch_tactile_frame(
                        batch[key], config.tactile_form, key in config.tactile_keys_2d
                    )
        return batch

    def gather_tactile(self, batch: dict[str, Tensor]) -> TactileInputs:
        """Stack the batch's tactile frames and resolve their no-contact references."""
        batch = self.ensure_tactile_prepared(batch)
        config = self.config
        keys = config.tactile_sensor_keys
        missing = [k for k in keys if k not in batch]
        if missing:
            present = sorted(k for k in batch if k.startswith("observation."))
            raise KeyError(
                f"tactile keys {missing} are missing from the batch. This checkpoint was trained with "
                f"{len(keys)} tactile sensors {keys}; the batch has {present}. Rename with --rename_map or "
                "check the sensor count."
            )
        for key in keys:  # values were checked where they were prepared (step or ensure_tactile_prepared)
            check_tactile_frame(key, batch[key], config.tactile_channels, check_finite=False)
        tactile = torch.stack([batch[k] for k in keys], dim=-4)
        from_episode = False
        if all(reference_key(k) in batch for k in keys):
            reference = torch.stack([batch[reference_key(k)] for k in keys], dim=-4)
        elif config.reference_mode != "first_frame":
            raise KeyError(
                f"reference_mode={config.reference_mode!r} but the batch has no {[reference_key(k) for k in keys]}: "
                "the `caat_tactile_processor` step attaches them; run the policy's preprocessor."
            )
        elif "episode_index" in batch:
            reference = self._dataset_reference(batch["episode_index"], tactile)
            if "index" in batch and self._first_frames_checked < _FIRST_FRAMES_TO_CHECK:
                first = batch["index"].reshape(-1).cpu() == self._reference_cache.first_index(
                    batch["episode_index"]
                )
                self._check_first_frames_are_untransformed(first, tactile, reference)
        else:
            reference, from_episode = self._episode_reference.get(tactile), True
        labels = batch.get(config.contact_label_key)
        if self.training:
            labels = self._training_contact_labels(labels, tactile, reference)
        return TactileInputs(tactile, reference, labels, from_episode, batch.get("index"))

    # ------------------------------------------------------------------------------------------
    # Contact labels in training: recorded, or derived from |T_t - T_ref|
    # ------------------------------------------------------------------------------------------
    def _derives_contact_labels(self) -> bool:
        """Whether a training batch without labels needs them derived: fusion='caat' (whose gammas follow the
        detector) without a pretrained detector."""
        return self.config.fusion == "caat" and not self.config.contact_detector_path

    def _training_contact_labels(
        self, labels: Tensor | None, tactile: Tensor, reference: Tensor
    ) -> Tensor | None:
        """The batch's recorded labels; else, for fusion='caat' without a pretrained detector, labels derived
        with `lerobot-caat-label-contact`'s rule from the batch's own T_t and T_ref (refused with
        ``derive_contact_labels=false``). Records where they came from in ``config.contact_label_source``."""
        from lerobot_caat.datasets import contact_labels

        config = self.config
        if labels is not None or not self._derives_contact_labels():
            if not self._contact_label_source_set:
                key = config.contact_label_key
                config.contact_label_source = (
                    {"source": "recorded", "key": key} if labels is not None else {"source": "none"}
                )
                self._contact_label_source_set = True
            return labels
        if not config.derive_contact_labels:
            raise contact_labels.label_free_training_error(config.contact_label_key)
        if self._contact_label_rule is None:
            self._contact_label_rule = contact_labels.ContactLabelRule.for_policy(config)
            self._survey_derived_labels()
        return self._contact_label_rule.labels(tactile, reference, config.tactile_normalization)

    def _survey_derived_labels(self) -> None:
        """Score the derived labels once on a few of the training dataset's frames (each episode's first frame,
        frames spread over the dataset; through the same tactile step and references as training), log them,
        and refuse degenerate ones (:func:`~lerobot_caat.datasets.contact_labels.check_derived_labels`)."""
        from lerobot_caat.datasets import contact_labels

        config, rule = self.config, self._contact_label_rule
        # With first-frame references an episode's first frame is its own reference: its second is the first
        # one the labels can tell anything about.
        first_frame = config.reference_mode == "first_frame"
        start_offset = 1 if first_frame else 0
        start_name = (
            "the second frame: the first is the reference"
            if first_frame
            else f"against reference_mode={config.reference_mode!r}"
        )
        meta = getattr(config, "_runtime_dataset_meta", None)
        start = spread = None
        if meta is not None:
            start_idx, spread_idx = contact_labels.survey_indices(meta, start_offset)
            start, spread = (self._derived_labels_at(meta, idx) for idx in (start_idx, spread_idx))
        names = [k.rsplit(".", 1)[-1].removeprefix("tactile_") for k in config.tactile_sensor_keys]
        logger.info(
            contact_labels.derived_labels_message(
                rule, config.contact_label_key, start, spread, names, start_name
            )
        )
        config.contact_label_source = {
            "source": "derived",
            "score": rule.score,
            "threshold": rule.threshold,
            "pixel_epsilon": rule.score_config.pixel_epsilon,
        }
        if start is not None:
            config.contact_label_source["first_frame_rate"] = contact_labels.contact_rates(start)[0]
            config.contact_label_source["frame_rate"] = contact_labels.contact_rates(spread)[0]
            contact_labels.check_derived_labels(start, spread, rule, config.contact_label_key)
        self._contact_label_source_set = True

    def _derived_labels_at(self, meta, indices: list[int], batch_size: int = 64) -> Tensor:
        """(N, S) derived labels of dataset frames ``indices``, read without transforms and prepared by the
        policy's own tactile step, as the training preprocessor does (references included)."""
        from lerobot.datasets.lerobot_dataset import LeRobotDataset

        from lerobot_caat.processor.tactile_processor import make_tactile_processor_step

        step = make_tactile_processor_step(self.config)
        dataset = LeRobotDataset(meta.repo_id, root=meta.root)
        loader = torch.utils.data.DataLoader(
            torch.utils.data.Subset(dataset, indices), batch_size=batch_size, shuffle=False
        )
        labels = []
        checked = self._first_frames_checked  # the survey's frames are no training batches: not counted
        for batch in loader:
            observation = {k: v for k, v in batch.items() if k.startswith("observation.")}
            # State-column sensors and windows are formed first, as the preprocessor does.
            observation = step.observation(TactileInputForming.from_config(self.config)(observation))
            batch = {**batch, **observation}
            batch.pop(self.config.contact_label_key, None)
            labels.append(self.gather_tactile(batch).labels.reshape(len(batch["index"]), -1).cpu())
        self._first_frames_checked = checked
        return torch.cat(labels) if labels else torch.zeros(0, len(self.config.tactile_sensor_keys))

    def _check_first_frames_are_untransformed(
        self, first: Tensor, tactile: Tensor, reference: Tensor
    ) -> None:
        """A training sample taken at its episode's first frame must equal its reference (that very frame).

        The reference is read from the dataset without transforms; LeRobot's image augmentation
        (``--dataset.image_transforms.enable=true``) transforms every camera key, tactile ones included, with
        parameters drawn per key and frame. The reference would then differ from the frames it is compared
        with, which breaks masking and the contact detector: refuse it. Checked until a few first frames
        have passed (each check reads the batch's ``index`` on the host).

        Args:
            first: (B,) bool, True for samples at their episode's first frame.
        """
        if not bool(first.any()):
            return
        current, ref = (x if x.ndim == 5 else x[:, -1] for x in (tactile, reference))  # current step
        first = first.to(current.device)
        worst = (current[first] - ref[first]).abs().amax(dim=(0, 2, 3, 4))  # (S,)
        bad = {
            k: round(d, 4)
            for k, d in zip(self.config.tactile_sensor_keys, worst.tolist(), strict=True)
            if d > 1e-4
        }
        if bad:
            raise ValueError(
                f"tactile keys {sorted(bad)}: frames at their episode's first frame differ from the no-contact "
                f"reference read from that same frame (max |difference| {bad}). The training dataset "
                "transforms tactile images (`--dataset.image_transforms.enable=true` augments every camera "
                "key, tactile sensors included) but not the reference, which breaks Dynamic Tactile Masking "
                "and the contact detector. Train with `--dataset.image_transforms.enable=false`."
            )
        self._first_frames_checked += int(first.sum())

    def _dataset_reference(self, episode_index: Tensor, tactile: Tensor) -> Tensor:
        if self._reference_cache is None:
            meta = getattr(self.config, "_runtime_dataset_meta", None)
            if meta is None:
                raise RuntimeError(
                    "reference_mode='first_frame' on a dataset batch needs the training dataset to read each "
                    "episode's first frame, but `config._runtime_dataset_meta` is unset (LeRobot's make_policy "
                    "sets it). Set it, or record a reference key and use reference_mode='key'."
                )
            forming = TactileInputForming.from_config(self.config)
            # State-column sensors and windows: first frames are formed like the preprocessor forms batches.
            cache, extra = (
                (FormedEpisodeReferenceCache, {"forming": forming})
                if forming.active
                else (EpisodeReferenceCache, {})
            )
            self._reference_cache = cache(
                meta,
                self.config.tactile_sensor_keys,
                tactile_transform(self.config),
                form=self.config.tactile_form,
                keys_2d=self.config.tactile_keys_2d,
                contact_label_key=self.config.contact_label_key,
                **extra,
            )
        reference = self._reference_cache(episode_index, tactile.device).to(tactile.dtype)
        # With an observation history (B, T, S, C, H, W) the one reference serves every step.
        while reference.ndim < tactile.ndim:
            reference = reference.unsqueeze(1)
        return reference.expand_as(tactile)

    def adapt_tactile_inputs(self, inputs: TactileInputs) -> TactileInputs:
        """Backbone hook between gathering and the model call (default: unchanged)."""
        return inputs

    @contextlib.contextmanager
    def tactile_handoff(self, batch: dict[str, Tensor]) -> Iterator[CAATHandoff]:
        """Gather the batch's tactile inputs, hand them to the model for the calls inside, always clear.

        Read ``handoff.tokens`` (set by the model) inside the block; the handoff is empty afterwards, also
        when the model raised.
        """
        handoff = self.hand_tactile_inputs(batch)
        try:
            yield handoff
        finally:
            handoff.clear()

    def hand_tactile_inputs(self, batch: dict[str, Tensor]) -> CAATHandoff:
        """The first half of :meth:`tactile_handoff` (the inputs stay until ``handoff.clear()``), for
        callers that drive the model's own methods directly, such as tests and benchmarks."""
        handoff: CAATHandoff = self.model.caat_handoff
        handoff.inputs = self.adapt_tactile_inputs(self.gather_tactile(batch))
        handoff.record = self.last_attention if self.record_attention else None
        return handoff

    # ------------------------------------------------------------------------------------------
    # Optimisation
    # ------------------------------------------------------------------------------------------
    def get_optim_params(self) -> Iterable | list[dict]:
        """The backbone's parameter groups, the fusion's scalars in their own (:meth:`with_fusion_scalar_group`)."""
        return self.with_fusion_scalar_group(super().get_optim_params())

    def with_fusion_scalar_group(self, groups: Iterable) -> Iterable | list[dict]:
        """``groups`` (parameters, or LeRobot's list of parameter-group dicts) with the fusion's scalars moved
        to a group of their own at ``optimizer_lr_fusion_scalars``; unchanged when that is None."""
        lr = self.config.optimizer_lr_fusion_scalars
        if lr is None or not self.config.has_tactile:
            return groups
        scalars = [p for p in self.model.caat.fusion_scalars() if p.requires_grad]
        if not scalars:
            return groups
        groups = list(groups)
        if groups and not isinstance(groups[0], dict):
            groups = [{"params": groups}]
        moved = {id(p) for p in scalars}
        kept = [{**g, "params": [p for p in g["params"] if id(p) not in moved]} for g in groups]
        return [*kept, {"params": scalars, "lr": lr}]

    # ------------------------------------------------------------------------------------------
    # Loss and logging
    # ------------------------------------------------------------------------------------------
    def add_contact_loss(
        self, loss: Tensor, metrics: dict, tokens: TactileTokens, labels: Tensor | None
    ) -> Tensor:
        """``loss`` plus the weighted contact BCE (when labels are present); the metrics go into ``metrics``."""
        contact_loss, contact_metrics = self.contact_loss(tokens, labels)
        metrics.update(contact_metrics)
        if contact_loss is not None and self.config.contact_loss_weight > 0:
            loss = loss + self.config.contact_loss_weight * contact_loss
        return loss

    def contact_loss(self, tokens: TactileTokens, labels: Tensor | None) -> tuple[Tensor | None, dict]:
        """BCE contact loss (when labels are present) and metrics for the training log."""
        metrics = {
            "contact_rate": tokens.contact.float().mean().item(),
            "tactile_keep_ratio": tokens.keep.float().mean().item(),
        }
        if self.training:
            # The detector's z on a frame equal to its reference (every episode's first frame with first-frame
            # references), and over the last labelled-contact frames: a detector that never switches shows.
            config = self.config
            sensors = len(config.tactile_sensor_keys)
            frame_shape = (sensors, config.tactile_channels, *config.tactile_frame_size)
            metrics["contact_rate_first_frame"] = float(
                detector_contact_at_reference(
                    self.model.caat.contact_detector, frame_shape, config.contact_threshold
                )
            )
        if labels is None:
            return None, metrics
        if self.training:
            on_contact = detector_on_labelled_contact(
                tokens.contact_logits, labels.to(tokens.contact_logits.device), self.config.contact_threshold
            )
            rate = self._detector_on_contact.update(on_contact.cpu())
            # Logged on every labelled step (NaN until a labelled-contact frame was seen): LeRobot reduces its
            # meters across ranks by position, so every rank must log the same keys.
            metrics["contact_rate_labelled_contact"] = float("nan") if rate is None else rate
        loss, accuracy = contact_loss_and_accuracy(
            tokens.contact_logits,
            labels.to(tokens.contact_logits.device),
            tokens.contact,
            self.config.contact_threshold,
        )
        metrics["contact_loss"] = loss.item()
        metrics["contact_accuracy"] = accuracy.item()
        return loss, metrics

    # ------------------------------------------------------------------------------------------
    # Inference-time input checks
    # ------------------------------------------------------------------------------------------
    def select_action(self, batch: dict[str, Tensor], **kwargs) -> Tensor:
        """The backbone's ``select_action`` after :meth:`check_inference_inputs`; the chunk prediction it
        triggers does not check the same batch again."""
        self.check_inference_inputs(batch)
        self._inference_inputs_checked = True
        try:
            return super().select_action(batch, **kwargs)
        finally:
            self._inference_inputs_checked = False

    def check_inference_inputs(self, batch: dict[str, Tensor], history: bool = False) -> None:
        """Refuse a batch that does not fit the config's inputs, naming the key, before any model work.

        Called by :meth:`select_action` and first thing in each backbone's ``predict_action_chunk`` (not in
        ``forward``: training batches come from the dataset, and the tactile step checks them).
        ``history``: the batch may carry an observation-history dim (diffusion's (B, T, ...)); only trailing
        dims and the batch size are checked then. Costs one host sync (all keys' value checks at once).
        """
        if getattr(self, "_inference_inputs_checked", False):
            return
        prepared = TACTILE_PREPARED_KEY in batch
        if not prepared:  # raw float arrays are checked in the layout the tactile transform takes them
            batch = self._raw_float_frames(batch)
        specs = policy_input_specs(self.config, tactile_prepared=prepared)
        # float32 is what the preprocessor gives; the parameters' dtype is fine too (e.g. a bf16 pipeline).
        dtypes = tuple(dict.fromkeys((torch.float32, next(self.parameters()).dtype)))
        check_inputs(batch, specs, batch_dims=None if history else 1, float_dtypes=dtypes)

    # ------------------------------------------------------------------------------------------
    # Visualisation
    # ------------------------------------------------------------------------------------------
    @contextlib.contextmanager
    def capture_attention(self, contributions: bool = False) -> Iterator[dict]:
        """Record readout attention weights, masks and contact state of the forward passes inside.

        Yields a dict filled by the model (``weights`` per decoder layer as (B, Lq, Lk), ``layout``,
        ``keep``, ``contact``, ``gammas``). Off by default, so training pays nothing for it.
        ``contributions``: also ``contributions``, per decoder layer a dict group -> (B, Lq) norm of that
        modality group's part of the readout (:func:`~lerobot_caat.core.fusion.group_contributions`;
        ``caat_act`` only: the list stays empty for the other backbones).
        """
        record: dict = {"contributions": []} if contributions else {}
        self.record_attention, self.last_attention = True, record
        try:
            yield record
        finally:
            self.record_attention = False

    # ------------------------------------------------------------------------------------------
    # Hub
    # ------------------------------------------------------------------------------------------
    def generate_model_card(
        self,
        dataset_repo_id: str,
        model_type: str,
        license: str | None,
        tags: list[str] | None,
        cfg=None,
        dataset_meta=None,
    ):
        """LeRobot's model card (its ``push_model_to_hub`` hook) with CAAT's sections on touch added."""
        card = super().generate_model_card(
            dataset_repo_id,
            model_type,
            license,
            [*(tags or []), *CARD_TAGS],
            cfg=cfg,
            dataset_meta=dataset_meta,
        )
        sections = caat_card_sections(self.config, self.config.repo_id, dataset_meta)
        results = find_eval_results(getattr(cfg, "output_dir", None))
        card.text = with_caat_sections(card.text, model_type, sections, results)
        return card

    # ------------------------------------------------------------------------------------------
    # Loading
    # ------------------------------------------------------------------------------------------
    @classmethod
    def from_pretrained(cls, *args, **kwargs):
        """LeRobot's ``from_pretrained``; the CAAT modules take the pretrained encoder and detector from the
        checkpoint, so ``tactile_encoder_path`` / ``contact_detector_path`` need not exist where it is loaded
        (:mod:`lerobot_caat.core.checkpoint_loading`)."""
        with building_from_checkpoint():
            return super().from_pretrained(*args, **kwargs)

    @classmethod
    def _load_as_safetensor(cls, model, model_file: str, map_location: str, strict: bool):
        from lerobot.utils.device_utils import resolve_safetensors_device

        missing, unexpected = load_model_as_safetensor(
            model, model_file, strict=False, device=resolve_safetensors_device(map_location)
        )
        average_prefix = f"{WEIGHT_AVERAGE_NAME}."
        average_missing = [k for k in missing if k.startswith(average_prefix)]
        if any(k.startswith(average_prefix) for k in unexpected):
            logger.warning(
                "Checkpoint %s carries a weight average, but this policy has `ema_decay`=None: its raw weights "
                "are loaded, the average is dropped.",
                model_file,
            )
            unexpected = [k for k in unexpected if not k.startswith(average_prefix)]
        missing = [k for k in missing if not k.startswith(average_prefix)]
        is_caat = [k for k in missing if f".{CAAT_MODULE_NAME}." in f".{k}"]
        other = [k for k in missing if k not in is_caat]
        if other or unexpected:
            raise ValueError(
                f"checkpoint {model_file} does not fit this {cls.name} policy: missing {other[:10]} "
                f"({len(other)} total), unexpected {unexpected[:10]} ({len(unexpected)} total)."
            )
        # A checkpoint without CAAT weights (a stock backbone): the pretrained encoder / detector the config
        # names are read now (they were not while the policy was rebuilt, see `from_pretrained`).
        for module in model.modules():
            if isinstance(module, CAATModule):
                is_caat = module.load_deferred_parts(is_caat)
        model.newly_initialized_keys = sorted(is_caat)
        if average_missing and getattr(model, WEIGHT_AVERAGE_NAME, None) is not None:
            # Fine-tuning a checkpoint saved without an average: it starts at the loaded weights.
            model.weight_average.reset_to(model)
            logger.warning(
                "Checkpoint %s has no weight average (`ema_decay` was off when it was saved): the average "
                "starts at its weights.",
                model_file,
            )
        if is_caat:
            modules = sorted({k.split(".")[k.split(".").index(CAAT_MODULE_NAME) + 1] for k in is_caat})
            logger.warning(
                "Checkpoint %s has no CAAT weights (a stock checkpoint?): all backbone weights loaded; "
                "newly initialised CAAT modules (%d tensors): %s.",
                model_file,
                len(is_caat),
                ", ".join(f"{CAAT_MODULE_NAME}.{m}" for m in modules),
            )
        return model
