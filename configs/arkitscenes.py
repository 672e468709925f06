"""NeRF-Det on ARKitScenes 3DOD: the paper's second benchmark, with the oriented head.

Prepare:   python -m nerfdet_jax.data.prepare arkitscenes --src=<download_dir>/3dod --data_dir=~/tensorflow_datasets
Train:     python train.py --config=configs/arkitscenes.py --workdir=runs/arkitscenes_r50
Variants:  --config=configs/arkitscenes.py:baseline   no NeRF branch, no opacity (ImVoxelNet-style, oriented)
           --config=configs/arkitscenes.py:depth      depth-supervised NeRF branch (lowres_depth)
Evaluate:  python eval.py --ckpt=runs/arkitscenes_r50

The paper's settings: the 17 classes of the ARKitScenes taxonomy, the 256 x 192 `lowres_wide` frames, 50 training
and 100 test source views, the ScanNet grid (40 x 40 x 16 voxels of 0.16 x 0.16 x 0.2 m around (0, 0, 0.5), the
reader puts each video's floor at z = 0 and centres it), the rotation predicted. The original released no
ARKitScenes code: the head is its oriented `SunRgbdImVoxelHeadV2` (7 regression outputs, rotated IoU loss, rotated
multi-class NMS), as others trained NeRF-Det on ARKitScenes; everything else is the ScanNet R50 recipe.
"""

import ml_collections

from nerfdet_jax.config_defaults import apply_variants, base_config
from nerfdet_jax.data import arkitscenes


def get_config(arg: str | None = None) -> ml_collections.ConfigDict:
  c = base_config()
  d = c.data
  d.name = 'arkitscenes_3dod'
  d.class_names = arkitscenes.CLASSES
  d.nyu40_ids = arkitscenes.CLASS_IDS   # the reader's class ids (1 + taxonomy index) in the NYU40 id slot
  d.image_size = (192, 256)             # lowres_wide, no resize
  d.train_n_images = 60                 # 50 sources + 10 NeRF targets
  d.eval_n_images = 101                 # 100 sources + 1 target
  c.head.oriented = True
  c.head.multilabel_nms = True
  return apply_variants(c, arg, 'configs/arkitscenes.py', {})
