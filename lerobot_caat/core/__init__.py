"""CAAT's backbone-independent parts, shared by ``caat_act``, ``caat_diffusion`` and ``caat_pi0``.

- :mod:`.config`: the CAAT configuration fields (a dataclass mixin) and the camera/tactile key split.
- :mod:`.tactile_images`: the one transform applied to current *and* reference tactile frames.
- :mod:`.tactile_encoder`: trainable patch encoder and frozen pretrained (timm) ViT encoder.
- :mod:`.masking`: Dynamic Tactile Masking (cosine similarity to the no-contact reference).
- :mod:`.contact_detector`: the CNN-MLP contact classifier on ``|T_t - T_ref|``.
- :mod:`.fusion`: contact-aware scaling, the learnable gate and the modality-partitioned readout.
- :mod:`.tactile_tokenizer`: encoder + masking + projection + positions + contact state in one module.
- :mod:`.reference`: where ``T_ref`` comes from (first frame of the episode, recorded key, blank image).
- :mod:`.policy_mixin`: policy-level plumbing (inputs, references across resets, losses, loading).
"""
