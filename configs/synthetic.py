"""The embedded default: procedural textured rooms and a small NeRF-Det that trains on 2 CPU cores.

Train + evaluate:  python train.py                    (this config, workdir runs/synthetic)
                   python train.py --config=configs/synthetic.py:baseline   (no NeRF branch, same budget)
                   python train.py --config=configs/synthetic.py:per_point  (the previous default's NeRF branch)
                   python train.py --config=configs/synthetic.py:epochs12   (the earlier 12-epoch schedule)
                   python train.py --config=configs/synthetic.py:epochs28   (twice the steps: the longer reference)
Tests:             --config=configs/synthetic.py:tiny  (a few seconds a step)
Evaluate:          python eval.py --ckpt=runs/synthetic

The rooms are generated on first use into `data.root` (a cache folder) and prepared into `data.data_dir`.
Every field is documented in `nerfdet_jax/config_defaults.py`.
"""

import os

import ml_collections

from nerfdet_jax.config_defaults import apply_common_variant, apply_variants, base_config
from nerfdet_jax.data import synthetic



def _cache_dir() -> str:
  return os.path.join(os.environ.get('XDG_CACHE_HOME', os.path.expanduser('~/.cache')), 'nerfdet_jax')


def get_config(arg: str | None = None) -> ml_collections.ConfigDict:
  c = base_config()
  d, m, n, h, o, t = c.data, c.model, c.nerf, c.head, c.optim, c.train
  d.name = 'synthetic_rooms'
  d.root = os.path.join(_cache_dir(), 'synthetic', 'default')
  d.data_dir = os.path.join(_cache_dir(), 'tfds')
  # The generator's furniture classes, with the NYU40 ids the ScanNet reader maps (so one reader serves both).
  d.class_names = synthetic.CLASSES
  d.nyu40_ids = tuple(synthetic.NYU40_IDS[name] for name in synthetic.CLASSES)
  d.image_size = (120, 160)
  d.train_n_images = 12                 # 10 sources + 2 NeRF targets
  d.train_target_views = 2
  d.eval_n_images = 21                  # 20 sources + 1 target
  d.eval_target_views = 1
  d.max_boxes = 16
  d.use_depth = True                    # the generator writes exact depth; only read when supervised
  d.repeat = 1
  d.synthetic.num_train_scenes = 96
  d.synthetic.num_val_scenes = 24
  d.synthetic.frames_per_scene = 40
  d.synthetic.render_size = (240, 320)

  m.backbone.depth = 18
  # No pretrained weights are used here: train the whole backbone from scratch, with batch statistics over the
  # views (a frozen random stem and frozen BatchNorm statistics would cripple it).
  m.backbone.frozen_stages = -1
  m.backbone.norm_eval = False
  m.fpn_channels = 64
  m.n_voxels = (32, 32, 12)
  m.voxel_size = (0.2, 0.2, 0.25)       # 6.4 x 6.4 x 3.0 m around (0, 0, 0.5)
  m.neck_channels = 64

  n.feature_channels = 16
  n.mlp_width = 64
  n.color_width = 32
  n.n_rays = 512
  n.n_samples = 32
  # The NeRF branch that learns the rooms (`:nerf_learns`, whose comments say what each switch does and the README
  # "What the NeRF branch learns" what each was measured to do; `:nerf_original` restores the original's): a
  # density that starts transparent and is integrated over the sample spacing, the colour as a learnt correction
  # on top of the sources' mean colour, trained with the absolute colour error (the squared error's blur costs
  # 1.3 dB, 0.06 SSIM and 0.12 m of depth RMSE at seed 0), the detection loss kept off the G-MLP, the gate
  # floored at 0.5 (the original's alpha V hides the object interiors the NeRF branch never sees and costs 4-7
  # points of mAP@0.25 here), and depth supervision (`:depth`) at a tenth of the original's weight (at 1 the
  # L1 in metres drowns the summed squared colour error: 23.5 dB on the held-out views at seed 0 against 25.3 dB
  # at 0.1, the held-out depth 0.37 against 0.41 m, both measured with the squared error; docs/nerf_branch.md).
  apply_common_variant(c, 'nerf_learns')
  # On top of it, measured here over three seeds (README "Results", docs/nerf_branch.md): the density's spatial
  # context (16 channels, `:context`) and the NeRF branch's parameters at 3x the learning rate (sharper views and
  # closer depth than the per-point field at one rate at every seed, the detector level), and whole views rendered
  # with the sources weighted by how close they look along each ray (k = 1000: the nearest ones; the density and
  # the depth do not read it, the views gain 2 dB and 0.06 SSIM). Training keeps the plain mean colour
  # (nerf.color_sharpness = 0): trained with k = 100 (one seed) the held-out depth was 0.05-0.09 m further off at
  # epochs 4 and 8 and 0.01 m at the end, the views 0.1 dB lower.
  apply_common_variant(c, 'context')
  c.optim.nerf_lr_mult = 3.0
  c.eval.nvs_color_sharpness = 1000.0

  h.nms_pre = 500
  h.max_outputs = 200

  o.lr = 1e-3
  # 14 epochs (672 steps), the rate divided by 10 at epochs 10 and 13 (the original's 12 with 8 and 11, the last
  # four and the last epoch at the lower rates), evaluated once, at the end: the time three evaluations took
  # goes to two more epochs within `make train`'s 30 minutes (seed 0: mAP@0.25 0.640 against 0.565 at 12 epochs;
  # README "Results"). `:epochs12` restores the 12-epoch schedule, evaluated every 4 epochs, of the runs that
  # chose the NeRF branch; `--config.train.eval_every_epochs=N` adds evaluations (held-out curves, ~1.5 min each).
  o.epochs = 14
  o.decay_epochs = (10, 13)
  c.runtime.cpu_devices = 2             # the 2-core default machine: 2 devices x 1 scene (~2x the throughput)
  c.runtime.log_every = 20
  c.runtime.checkpoint_every = 200
  t.eval_every_epochs = 0               # only at the end (train.eval_at_end)
  c.eval.nvs = True                     # every evaluation also renders the held-out views (PSNR, SSIM, depth)
  c.eval.nvs_novel_views = 4            # the 'nearest' protocol on 40-frame rooms: 4 novel views x 20 sources
  c.eval.nvs_nearest_sources = 20

  return apply_variants(c, arg, 'configs/synthetic.py', {'tiny': _tiny, 'oriented': _oriented,
                                                         'per_point': _per_point, 'epochs12': _epochs12,
                                                         'epochs28': _epochs28})


def _epochs12(c: ml_collections.ConfigDict) -> None:
  """The 12-epoch schedule (576 steps, the rate / 10 at epochs 8 and 11, as the original's) evaluated every 4
  epochs: the schedule of the runs that chose the NeRF branch (the README's rows that say so)."""
  c.optim.epochs = 12
  c.optim.decay_epochs = (8, 11)
  c.train.eval_every_epochs = 4


def _epochs28(c: ml_collections.ConfigDict) -> None:
  """Twice the default's steps (28 epochs, 1344 steps, the rate / 10 at epochs 20 and 26: the default's 10 and 13
  doubled), evaluated once at the end: the longer reference schedule, on which the detector is much nearer
  convergence (seed 0: +7 to +12 points of mAP@0.25 over 14 epochs). It took 42-55 min on 2 cores on slower
  evenings (about 27 expected at the faster days' 1 step/s), past `make train`'s 30; the README's 28-epoch rows
  use it."""
  c.optim.epochs = 28
  c.optim.decay_epochs = (20, 26)


def _per_point(c: ml_collections.ConfigDict) -> None:
  """The previous default's NeRF branch: the per-point field (no spatial context), one learning rate, whole views
  rendered with the sources' plain mean colour (the README's rows of the previous default)."""
  c.nerf.context_channels = 0
  c.optim.nerf_lr_mult = 1.0
  c.eval.nvs_color_sharpness = -1.0


def _oriented(c: ml_collections.ConfigDict) -> None:
  """Rooms whose furniture is turned by any yaw, and the oriented head (boxes with yaw, rotated IoU loss and NMS,
  the mAP with the oriented IoU). Combine with `baseline` for the same detector without the NeRF branch."""
  d = c.data
  d.synthetic.oriented = True
  # Its own rooms folder: the generator settings differ from the axis-aligned rooms'.
  d.root = os.path.join(os.path.dirname(d.root), os.path.basename(d.root) + '_oriented')
  c.head.oriented = True
  c.head.multilabel_nms = True          # the original's oriented head: box3d_multiclass_nms over every class score


def _tiny(c: ml_collections.ConfigDict) -> None:
  """Seconds per step on 2 cores, every code path on: for tests and smoke runs."""
  d, m, n, h, o, t = c.data, c.model, c.nerf, c.head, c.optim, c.train
  d.root = os.path.join(_cache_dir(), 'synthetic', 'tiny')
  d.image_size = (48, 64)
  d.train_n_images = 5
  d.train_target_views = 1
  d.eval_n_images = 5
  d.eval_target_views = 1
  d.max_boxes = 12
  c.runtime.worker_count = 0
  d.synthetic.num_train_scenes = 4
  d.synthetic.num_val_scenes = 2
  d.synthetic.frames_per_scene = 8
  d.synthetic.render_size = (96, 128)
  m.fpn_channels = 16
  m.n_voxels = (16, 16, 8)
  m.voxel_size = (0.4, 0.4, 0.4)
  m.neck_channels = 16
  # XLA's own 3D convolution: at this volume's size the loss and gradients compile in 25 s instead of the CPU
  # Winograd / im2col's ('auto') 29 s and run in 0.5-0.6 s instead of 0.46 s (2 cores, beside a training); the
  # compile is what the tests spend. The implementations compute the same function (tests/test_layers.py,
  # tests/test_neck3d.py).
  m.conv3d_impl = 'xla'
  # The per-point field at one learning rate, rendered with the plain mean colour (the tests of the context, the
  # NeRF rate and the colour sharpness turn them on where they test them).
  _per_point(c)
  n.feature_channels = 8
  n.mlp_width = 32
  n.color_width = 16
  n.n_rays = 64
  n.n_samples = 16
  n.min_observed_samples = 3            # of 16 samples (the original's 9 of 64 would leave few rays at 4 views)
  n.render_chunk = 256
  h.nms_pre = 100
  h.max_outputs = 50
  o.epochs = 2
  c.runtime.log_every = 1
  c.runtime.checkpoint_every = 2
  t.eval_every_epochs = 0
