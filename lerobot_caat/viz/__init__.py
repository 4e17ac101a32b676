"""Visualise what a CAAT policy attends to (``lerobot-caat-viz``, docs/visualisation.md).

- :mod:`.tokens`: which key of a recorded readout is which token on which image, per backbone;
- :mod:`.attention_maps`: a record -> per-modality masses and per-image token maps (numpy, exact);
- :mod:`.overlay`: token maps -> upsampled, coloured overlays, masked tokens hatched;
- :mod:`.rollout`: env episodes (LeRobot's rollout) and recorded episodes, one record per step;
- :mod:`.plots`: matplotlib figures (Agg) from the per-step numbers;
- :mod:`.video`: one frame per step, MP4 via LeRobot's ``write_video``;
- :mod:`.report`: the per-episode outputs (``steps.json``, ``attention.mp4``, ``frames.png``,
  ``modality_mass.png``).
"""
