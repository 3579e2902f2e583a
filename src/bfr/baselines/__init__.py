"""Baselines a repair is weighed against at scoring time: Tent (:mod:`bfr.baselines.tent`), test-time
adaptation of the host's normalization layers. Full fine-tuning is a training, ``bfr.training.finetune``."""
