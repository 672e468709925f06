"""Trains NeRF-Det from a checkout: `python train.py [flags]` is `nerfdet-train [flags]`
(nerfdet_jax/scripts/train.py, which documents the flags)."""

from nerfdet_jax.scripts import train

if __name__ == '__main__':
  train.run()
