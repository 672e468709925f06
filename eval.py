"""Evaluates a trained NeRF-Det from a checkout: `python eval.py [flags]` is `nerfdet-eval [flags]`
(nerfdet_jax/scripts/eval.py, which documents the flags)."""

from nerfdet_jax.scripts import eval as eval_script

if __name__ == '__main__':
  eval_script.run()
