"""Does a trained tactile policy use touch? Offline diagnosis on recorded episodes (``lerobot-caat-diagnose``).

No simulator: the policy predicts action chunks on held-out frames of any LeRobot dataset, once with the
recorded touch and once per touch ablation, and the outputs are compared frame by frame.

- :mod:`.episodes`: held-out episodes, their frames, donor frames for the shuffled ablation, batches;
- :mod:`.touch_ablation`: frozen / shuffled touch on a preprocessed batch (the policy's own references);
- :mod:`.readout`: per-sample modality masses, DTM keep ratio and contact state of an attention record;
- :mod:`.touch_use`: the per-frame run, the before / after-contact summary and the verdict rule;
- :mod:`.plots`: the one-figure summary (PNG);
- :mod:`.report`: one diagnosis start to end (what `lerobot-caat-diagnose` runs): JSON and PNG;
- :mod:`.probes`: ridge probes (held-out R^2) of the research script ``benchmarks/diagnose_touch.py``.
"""
