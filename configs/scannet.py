"""NeRF-Det on ScanNet v2: the released R50 "long-frame-low-res" recipe.

Train:     python train.py --config=configs/scannet.py --workdir=runs/scannet_r50
Variants:  --config=configs/scannet.py:depth        depth-supervised NeRF branch (R50*)
           --config=configs/scannet.py:r101         ResNet-101, 38 source views
           --config=configs/scannet.py:r101,depth   R101* of the original README
           --config=configs/scannet.py:paper        20 train / 50 test source views at 640x480 (R101 orig-res)
           --config=configs/scannet.py:baseline     no NeRF branch, no opacity (ImVoxelNet-style)
           --config=configs/scannet.py:bf16         bfloat16 convolutions (rendering and statistics stay float32)
Evaluate:  python eval.py --ckpt=runs/scannet_r50

The values are those of the original's `configs/nerfdet/nerfdet_res50_2x_low_res.py`; every field is documented in
`nerfdet_jax/config_defaults.py`. Prepare the data first (README, "Preparing ScanNet").
"""

import ml_collections

from nerfdet_jax.config_defaults import apply_variants, base_config


def _r101(c: ml_collections.ConfigDict) -> None:
  c.model.backbone.depth = 101
  c.data.train_n_images = 48             # 38 sources + 10 targets


def _paper(c: ml_collections.ConfigDict) -> None:
  # nerfdet_res101_2x_orign_res_depth_sp.py: 640x480, 20 train / 50 test sources, depth supervision.
  c.model.backbone.depth = 101
  c.data.image_size = (480, 640)
  c.data.train_n_images = 30
  c.data.eval_n_images = 51
  c.data.use_depth = True
  c.nerf.depth_supervision = True


def get_config(arg: str | None = None) -> ml_collections.ConfigDict:
  return apply_variants(base_config(), arg, 'configs/scannet.py', {'r101': _r101, 'paper': _paper})
