"""The configs that ship with nerfdet_jax (installed as the package `nerfdet_jax.configs`): `--config=NAME[:variant]`
picks one by name (`synthetic`, `scannet:depth`), `--config=configs/NAME.py` by path in a checkout."""
