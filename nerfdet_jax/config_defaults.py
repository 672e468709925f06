"""The full config tree with the defaults of the original's released R50 low-res ScanNet recipe.

`configs/scannet.py` and `configs/synthetic.py` start from `base_config()`; every field is documented here once.
The numbers follow the original's `configs/nerfdet/nerfdet_res50_2x_low_res.py` unless a comment says otherwise.
"""

from collections.abc import Callable

import ml_collections

from nerfdet_jax import errors

SCANNET_CLASSES = (
    'cabinet', 'bed', 'chair', 'sofa', 'table', 'door', 'window', 'bookshelf', 'picture', 'counter', 'desk',
    'curtain', 'refrigerator', 'showercurtrain', 'toilet', 'sink', 'bathtub', 'garbagebin')
# NYU40 ids of the 18 benchmark classes, in label order.
SCANNET_NYU40_IDS = (3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 14, 16, 24, 28, 33, 34, 36, 39)


def base_config() -> ml_collections.ConfigDict:
  """The full config tree with the released R50 low-res values. Other configs start from this."""
  c = ml_collections.ConfigDict()
  c.seed = 0
  # PRNG implementation of the run's keys. 'rbg' compiles faster than 'threefry2x32' on CPU
  # (benchmarks/HISTORY.md) and is deterministic on a given backend; its streams may differ across backends.
  c.rng_impl = 'rbg'

  # ------------------------------------------------------------------ data
  c.data = d = ml_collections.ConfigDict()
  d.name = 'scannet_multiview'          # TFDS builder: 'scannet_multiview' or 'synthetic_rooms'
  d.root = ''                           # folder in ScanNet posed-images layout (for prepare / --scene)
  d.data_dir = '~/tensorflow_datasets'  # where the prepared TFDS (array_record) data lives
  d.class_names = SCANNET_CLASSES
  d.nyu40_ids = SCANNET_NYU40_IDS       # label i <- NYU40 id nyu40_ids[i]; other ids are dropped
  d.train_split = 'train'
  d.val_split = 'validation'
  d.image_size = (240, 320)             # (H, W) after keep-ratio resize + zero pad
  d.train_n_images = 50                 # frames drawn per scene in training
  d.train_target_views = 10             # of those, NeRF targets (removed from the sources) -> 40 sources
  d.eval_n_images = 101                 # frames drawn per scene at evaluation
  d.eval_target_views = 1               # -> 100 sources
  d.eval_seed = 0                       # evaluation views are drawn from fold(eval_seed, scene) every run
  d.origin = (0.0, 0.0, 0.5)            # voxel-grid centre, ScanNet axis-aligned frame, metres
  d.origin_shift_std = (0.7, 0.7, 0.0)  # training-time N(0, std) shift of the origin (RandomShiftOrigin)
  d.max_boxes = 64                      # boxes padded to this many (ScanNet val max is 55 in 18 classes)
  d.use_depth = False                   # load target-view depth (needed by nerf.depth_supervision)
  d.repeat = 6                          # RepeatDataset(times=6): one "epoch" is 6 passes over the scenes
  d.shuffle = True
  # Procedural rooms (data.name = 'synthetic_rooms'); ignored for ScanNet.
  d.synthetic = ml_collections.ConfigDict()
  d.synthetic.num_train_scenes = 96
  d.synthetic.num_val_scenes = 24
  d.synthetic.frames_per_scene = 40
  d.synthetic.render_size = (240, 320)  # (H, W) of the written jpg / png frames
  d.synthetic.min_objects = 3
  d.synthetic.max_objects = 10
  d.synthetic.seed = 0
  d.synthetic.oriented = False          # turn every object by a yaw (boxes then carry it): the `:oriented` rooms

  # ------------------------------------------------------------------ model
  c.model = m = ml_collections.ConfigDict()
  m.dtype = 'float32'                   # 'float32' or 'bfloat16' for backbone, FPN and 3D convolutions
  m.backbone = ml_collections.ConfigDict()
  m.backbone.depth = 50                 # ResNet 18 / 34 / 50 / 101
  m.backbone.frozen_stages = 1          # stem + layer1 frozen (-1: nothing frozen)
  m.backbone.norm_eval = True           # every backbone BatchNorm frozen (eval mode); False: batch statistics
  m.backbone.pretrained = ''            # a torchvision / timm ResNet .safetensors file; '' = random init
  m.fpn_channels = 256                  # P2 channels (only P2, stride 4, is computed)
  m.feature_stride = 4
  m.n_voxels = (40, 40, 16)
  m.voxel_size = (0.16, 0.16, 0.2)      # metres
  m.neck_channels = 128                 # FastIndoorImVoxelNeck out_channels
  m.neck_blocks = (1, 1, 1)
  m.conv3d_impl = 'auto'                # 'auto' (per backend and shape) or one of models/layers.CONV_IMPLS: 'xla',
                                        # 'slices', 'stack2d', 'im2col', 'taps', 'winograd', 'winograd4' (the same
                                        # function up to float rounding; tests/test_layers.py)
  m.lift_remat = True                   # jax.checkpoint on the per-view lifting body
  m.use_opacity = True                  # G-MLP opacity weighting of the volume (off in the baseline)
  m.opacity_mode = 'gate'               # how the opacity reaches the detector: 'gate' (the original: the neck reads
                                        # alpha * V) or 'concat' (it reads [V, alpha * V, alpha], 2C + 1 channels:
                                        # the ungated features stay, the gated ones and the opacity are added)
  m.opacity_floor = 0.0                 # the gate is f + (1 - f) alpha instead of alpha (original: 0): a floor f
                                        # keeps a share of the features of voxels the opacity calls empty
                                        # (object interiors, which the NeRF branch never sees)
  m.view_visibility = False             # lift each voxel's features from the views that see it unoccluded: each
                                        # view weighted by f + (1 - f) T, T its transmittance through the voxel
                                        # opacity from the camera to the voxel (lifting.view_transmittance;
                                        # original: False, every view that sees the voxel counts alike)
  m.visibility_floor = 0.05             # f: the weight of a fully hidden view (1: the plain mean)
  m.visibility_steps = 32               # opacity samples per camera-to-voxel segment
  m.detector = True                     # False (variant nerf_only): no 3D neck, head or detection loss; the G-MLP
                                        # and the 2D network learn from the rendering loss alone
  # The original's computation where this project computes otherwise and its released weights notice
  # (variant `original`; README, "Differences from the original"). All False: this project's way.
  m.original = o = ml_collections.ConfigDict()
  o.image_hw = (0, 0)                   # the resized frames' size before padding, which the original's quirks
                                        # refer to (ScanNet's 1296 x 968 frames -> (239, 320)); (0, 0) = image_size
  o.zero_padding = False                # pad the NORMALISED images with zeros (the original pads after Normalize;
                                        # here the uint8 frame is zero-padded, i.e. padded with -mean / std)
  o.bgr_colors = False                  # NeRF statistics and targets in BGR order after the original's truncating
                                        # uint8 round trip of the normalised image (floor, padding = the mean)
  o.unpadded_lifting = False            # P2 sliced to image_hw // stride before the lifting (59 of 60 rows)
  o.voxel_statistics = False            # the voxel path's G-MLP input as the original (lifting.
                                        # original_voxel_statistics): nearest pixel, the `mapping` bias of views
                                        # that miss in the mean, variance over all views, 1e6 where unseen,
                                        # mean / exp(-var) interleaved per channel
  o.ray_statistics = False              # the ray samples' G-MLP input as the original (lifting.
                                        # original_ray_statistics): coordinates normalised by image_hw on the
                                        # padded image and on the sliced feature map, zero padding, variance over
                                        # all views
  o.ray_pixel_offset = False            # rays through (u + 0.5, v + 0.5) of the integer pixel whose colour they
                                        # are compared with (here: through the pixel centre)
  o.height_ratio_intrinsics = False     # the data pipeline scales both intrinsic rows by the height ratio (here:
                                        # each row by its own axis' ratio)
  o.batch_depth_clamp = False           # rendered depth clamped to the sample range of the whole ray batch (here:
                                        # of each ray; they differ only with jittered training samples)

  # ------------------------------------------------------------------ NeRF branch / shared G-MLP
  c.nerf = n = ml_collections.ConfigDict()
  n.enabled = True                      # NeRF rendering loss in training (off in the baseline)
  n.feature_channels = 32               # `mapping`: Linear(fpn_channels -> 32); 0: the G-MLP reads the colour
                                        # statistics alone (original: 32)
  n.mlp_width = 256
  n.mlp_depth = 4                       # skip concat after the last trunk layer -> 256 + 133 = 389
  n.pe_freqs = 10                       # positional encoding of world points, no pi factor
  n.dir_freqs = 4                       # encoding of the (unnormalised) ray direction
  n.color_pe_freqs = -1                 # >= 0: the colour head also reads PE(point) at these frequencies (then
                                        # pe_freqs, the trunk's and the density's, can be lower); -1: it does not
                                        # (original: -1)
  n.color_width = 128
  n.n_rays = 2048
  n.n_samples = 64
  n.near = 0.2
  n.far = 8.0
  n.margin = 10                         # pixels excluded at each image border when drawing rays
  n.min_views = 2                       # a sample is observed if >= this many source views see it
  n.min_observed_samples = 9            # a ray enters the loss if >= this many samples are observed (> 8)
  n.depth_supervision = False
  n.photometric_weight = 1.0
  n.photometric_loss = 'l2'             # the per-ray colour error, summed over R, G, B: 'l2' (squared, the
                                        # original's) or 'l1' (absolute; `losses.photometric_loss`)
  n.depth_weight = 1.0                  # of the depth term (metres, `depth_loss`) beside the colour error (original: 1)
  n.depth_loss = 'expected'             # how the depth term scores a ray: 'expected' (the original: the L1 of the
                                        # rendered, expected depth) or 'weights' (the weights' mean distance from
                                        # the true depth, met only by weights on the surface; losses.
                                        # weights_depth_loss)
  n.depth_error = 'l1'                  # the distance either scores: 'l1' (metres, the original's) or 'l2'
                                        # (square metres: a ray weighs by its error, as in the RMSE reported)
  n.distortion_weight = 0.0             # mip-NeRF 360's distortion loss on the ray weights, per metre
                                        # (`rendering.distortion`; the original has none: 0)
  n.render_chunk = 2048                 # rays per chunk when rendering whole images at evaluation
  # The density field. The original: sigma = ReLU(head), alpha = 1 - exp(-sigma) per sample (no spacing), the
  # G-MLP fed exp(-var) of colours in [0, 1] (a variance of a few thousandths: the input is ~1 everywhere).
  n.density_activation = 'relu'         # 'relu' (the original) or 'softplus'
  n.density_bias = 0.0                  # added to the sigma head's output before the activation (original: 0)
  n.color_mode = 'mlp'                  # 'mlp' (the original's C-MLP), 'residual' (C-MLP logit on top of the
                                        # sources' mean colour) or 'mean' (the sources' mean colour): GeometryMLP
  n.color_sharpness = 0.0               # > 0: on the rays, that mean colour weights the sources by how close
                                        # they look along the ray, exp(k (cos - 1)) (IBRNet-like blending,
                                        # `lifting.direction_weighted_colors`); 0: the plain mean (the original
                                        # has no such colour: 'mlp')
  n.variance_scale = 1.0                # k in the G-MLP input exp(-k var) (original: 1)
  n.rgb_variance_scale = 0.0            # > 0: the colour channels' own k (variance_scale then scales only the
                                        # features); 0: variance_scale for every channel (original: 0)
  n.contrast_radius = 0                 # > 0: the G-MLP also reads `lifting.variance_contrast` of the colour
                                        # variance, over +-radius samples along each ray and +-radius voxels along
                                        # each grid axis (a comparison with the points around; original: 0, none)
  n.patch_radius = 0                    # > 0: the statistics read a patch of (2 r + 1)^2 source pixels around each
                                        # projection, the pixel's own first, instead of its colour alone: the
                                        # mean and exp(-k var) of every patch channel (`lifting.patch_colors`; the
                                        # original: 0, the pixel's colour)
  n.patch_step = 1                      # pixels between the patch's samples
  n.context_channels = 0                # > 0: the density gets a spatial context, a 3D CNN over the view
                                        # statistics of a lattice over the detector's grid, sampled trilinearly
                                        # at every field point and appended to its statistics
                                        # (`models.gmlp.StatisticsContext`; original: 0, a per-point field)
  n.view_depth_scale = 0.0              # > 0: the mapped features get one more channel, a depth map D per source
                                        # view (metres, near + softplus of a 1 x 1 layer on P2 that starts at
                                        # zero: 3 m everywhere), and the statistics read, in its place,
                                        # exp(-((z_v - D_v) / s)^2) of each point's depth z_v in view v, s this
                                        # scale in metres: how well the point agrees with what each source's 2D
                                        # features say about depth (`lifting.view_statistics`; original: 0, none)
  n.view_depth_weight = 0.0             # with view_depth_scale > 0 and data.use_depth: the weight of the L1
                                        # between D and the depth, in each source, of the true surface points of
                                        # the training rays (`lifting.view_depth_error`); 0: D learns through
                                        # the field only (the error is logged either way, as 'view_depth')
  n.context_layers = 3                  # 3x3x3 convolutions of the context CNN (receptive field 2 x layers + 1
                                        # lattice points per axis)
  n.context_subdivision = 1             # lattice points per detector voxel edge (1: the detector's grid)
  n.alpha_spacing = False               # alpha = 1 - exp(-sigma delta), delta the samples' spacing in metres on
                                        # rays and the mean voxel edge at voxels (original: False, delta = 1)
  n.n_importance = 0                    # coarse-to-fine: samples per ray placed by the coarse weights, rendered
                                        # with the coarse ones by the same field (original: 0, no fine pass)
  n.coarse_weight = 1.0                 # weight of the coarse rendering's photometric loss (with n_importance)
  n.feature_grad_scale = 1.0            # scale of the NeRF branch's gradient into the 2D backbone and FPN (through
                                        # the `mapping` of their features; original: 1; 0: the backbone learns
                                        # from the detection loss alone and the NeRF branch trains mapping + G-MLP)
  n.opacity_grad_scale = 1.0            # scale of the detection loss's gradient into the opacity (and through it
                                        # the G-MLP); 0 = stop-gradient (original: 1)

  # ------------------------------------------------------------------ detection head
  c.head = h = ml_collections.ConfigDict()
  h.limit = 27                          # level choice: coarsest level with >= 27 interior locations
  h.centerness_topk = 18
  h.focal_alpha = 0.25
  h.focal_gamma = 2.0
  h.cls_weight = 1.0
  h.centerness_weight = 1.0
  h.bbox_weight = 1.0
  h.nms_pre = 1000                      # top locations per level before NMS
  h.score_thr = 0.01
  h.iou_thr = 0.25                      # class-aware NMS: axis-aligned 3D IoU, or bird's-eye IoU when oriented
  h.oriented = False                    # oriented boxes (yaw): the original's SunRgbdImVoxelHeadV2 (7 regression
                                        # outputs, targets in the box's frame, rotated IoU loss, rotated NMS);
                                        # the batch's boxes then carry their yaw ([S, B, 7])
  h.multilabel_nms = False              # NMS candidates: every (location, class) pair above score_thr (the
                                        # original's oriented head, box3d_multiclass_nms) instead of each
                                        # location's best class (its ScanNet head); the oriented configs set True
  h.max_outputs = 1000                  # fixed-size NMS output (valid mask marks the real ones)

  # ------------------------------------------------------------------ optimiser
  c.optim = o = ml_collections.ConfigDict()
  o.lr = 2e-4
  o.weight_decay = 1e-4
  o.backbone_lr_mult = 0.1
  o.nerf_lr_mult = 1.0                  # learning rate x this for the NeRF branch's own parameters (G-MLP,
                                        # mapping, context; train_lib.NERF_PARAMS; original: 1, the same lr)
  o.b1 = 0.9
  o.b2 = 0.999
  o.eps = 1e-8
  o.grad_clip_norm = 35.0
  o.epochs = 12
  o.decay_epochs = (8, 11)
  o.decay_factor = 0.1
  o.warmup_steps = 0

  # ------------------------------------------------------------------ training loop
  c.train = t = ml_collections.ConfigDict()
  t.scenes_per_device = 1
  t.num_steps = -1                      # -1: derived from optim.epochs, data.repeat, dataset size, global batch
  t.eval_every_epochs = 1               # periodic evaluation; 0 = only at the end
  t.eval_max_scenes = -1                # -1: the whole validation split
  t.eval_at_end = True                  # also evaluate at the last step (False: only every eval_every_epochs, e.g.
                                        # a run that only needs its checkpoints; a resumed run may change it)

  # ------------------------------------------------------------------ runtime
  # Where and how a run executes, not what it learns: a run resumes with any of these changed (the resume check
  # ignores the whole section), and train.py / eval.py set up devices and processes from them before anything
  # else. (The global batch is train.scenes_per_device x the device count, so cpu_devices does change it.)
  c.runtime = r = ml_collections.ConfigDict()
  r.cpu_devices = 0                     # > 0: split the host CPU into this many JAX devices (data-parallel on
                                        # CPU cores; XLA's CPU convolutions use few threads each). 0: JAX default
  r.coordinator_address = ''            # multi-host: 'host:port' (or set JAX_COORDINATOR_ADDRESS)
  r.num_processes = 1
  r.process_id = 0
  r.worker_count = 2                    # grain worker processes (0 = in the main process)
  r.worker_buffer_size = 2
  r.log_every = 50                      # training steps between metric lines
  r.checkpoint_every = 1000             # training steps between checkpoints (and one at the end)
  r.keep_checkpoints = 3                # latest checkpoints kept (the best one is kept apart)

  # ------------------------------------------------------------------ evaluation
  c.eval = e = ml_collections.ConfigDict()
  e.iou_thresholds = (0.25, 0.5)
  e.max_scenes = -1
  e.nvs = False
  e.nvs_views = 1                       # held-out target views rendered per scene with --nvs
  e.nvs_protocol = 'heldout'            # --nvs renders: 'heldout' (the evaluation draw's held-out target view
                                        # from its sources) or 'nearest' (the paper's / IBRNet's protocol: per scene
                                        # nvs_novel_views views, each from its nvs_nearest_sources nearest frames)
  e.nvs_novel_views = 10                # the paper: 10 novel views per ScanNet scene
  e.nvs_nearest_sources = 50            # the paper: 50 source views
  e.nvs_samples = 0                     # samples per ray when rendering whole views (0: nerf.n_samples, as in
                                        # training; with nerf.alpha_spacing the field's alpha follows the spacing)
  e.nvs_color_sharpness = -1.0          # the rays' colour sharpness when rendering whole views (< 0:
                                        # nerf.color_sharpness, as in training; any checkpoint can render with
                                        # another, e.g. one trained with the plain mean)
  e.visualize = 0                       # scenes drawn with --visualize
  e.center_grid = 'none'                # 'none' | 'cameras' | 'depth': place the grid on a custom capture
  e.visualize_views = 3                 # source views (evenly spread) drawn with boxes per pictured scene
  e.visualize_score_thr = 0.1           # predictions at or above this score go into pictures and PLY files
  e.visualize_point_frames = 4          # frames whose depth is back-projected into the PLY / top view
  return c


def _depth(c: ml_collections.ConfigDict) -> None:
  c.data.use_depth = True
  c.nerf.depth_supervision = True


def _baseline(c: ml_collections.ConfigDict) -> None:
  # ImVoxelNet-style: no NeRF branch and no opacity weighting (the G-MLP is then unused).
  c.nerf.enabled = False
  c.model.use_opacity = False


def _nerf_only(c: ml_collections.ConfigDict) -> None:
  # The opacity is still computed (for the logs' alpha statistics); nothing downstream uses it.
  c.model.detector = False


def _nerf_learns(c: ml_collections.ConfigDict) -> None:
  # The NeRF branch of the synthetic default on any dataset (README, "What the NeRF branch learns"), with its
  # floored gate and its depth weight (0.1, used with `depth`); configs/synthetic.py applies it.
  n = c.nerf
  n.density_activation, n.density_bias, n.alpha_spacing = 'softplus', -1.0, True
  n.color_mode, n.opacity_grad_scale, n.depth_weight = 'residual', 0.0, 0.1
  n.photometric_loss = 'l1'
  c.model.opacity_floor = 0.5


def _context(c: ml_collections.ConfigDict) -> None:
  # The density's spatial context at the channel count measured on the synthetic rooms (README, "What the NeRF
  # branch learns"): with `depth` it renders sharper views and closer depth at every seed, detecting level.
  c.nerf.context_channels = 16


def _nerf_original(c: ml_collections.ConfigDict) -> None:
  # The original's NeRF branch: ReLU density per sample, no spacing, C-MLP colour, detection gradient into
  # the G-MLP, the gate alpha V without a floor.
  n = c.nerf
  n.density_activation, n.density_bias, n.alpha_spacing = 'relu', 0.0, False
  n.color_mode, n.variance_scale, n.n_importance, n.opacity_grad_scale = 'mlp', 1.0, 0, 1.0
  n.rgb_variance_scale, n.pe_freqs, n.color_pe_freqs, n.depth_weight = 0.0, 10, -1, 1.0
  n.contrast_radius, n.photometric_loss, n.context_channels, n.color_sharpness = 0, 'l2', 0, 0.0
  n.depth_loss, n.depth_error, n.patch_radius = 'expected', 'l1', 0
  c.optim.nerf_lr_mult = 1.0            # the original trains every parameter at one rate
  c.eval.nvs_color_sharpness = -1.0     # and renders its C-MLP colour (no image-based colour to weight)
  c.model.opacity_floor = 0.0


def _original(c: ml_collections.ConfigDict) -> None:
  # The original's computation throughout (the released checkpoints' model), its NeRF branch included.
  _nerf_original(c)
  o = c.model.original
  o.zero_padding = o.bgr_colors = o.unpadded_lifting = o.voxel_statistics = True
  o.ray_statistics = o.ray_pixel_offset = o.batch_depth_clamp = o.height_ratio_intrinsics = True
  if c.data.name == 'scannet_multiview':
    # ScanNet's 1296 x 968 colour frames resized with the keep-ratio rule (320 x 239 at the low-res size).
    height, width = c.data.image_size
    scale = min(width / 1296, height / 968)
    o.image_hw = (int(968 * scale + 0.5), int(1296 * scale + 0.5))


def _bf16(c: ml_collections.ConfigDict) -> None:
  c.model.dtype = 'bfloat16'


# The variants every dataset config accepts (`--config=FILE:name,name`), name -> function editing the config in
# place; a config file's own variants come after these.
COMMON_VARIANTS: dict[str, Callable[[ml_collections.ConfigDict], None]] = {
    'depth': _depth, 'baseline': _baseline, 'nerf_only': _nerf_only, 'nerf_learns': _nerf_learns,
    'context': _context, 'nerf_original': _nerf_original, 'original': _original, 'bf16': _bf16}


def apply_common_variant(c: ml_collections.ConfigDict, variant: str) -> bool:
  """Applies a variant shared by every dataset config in place; returns False if `variant` is not one of them."""
  if variant not in COMMON_VARIANTS:
    return False
  COMMON_VARIANTS[variant](c)
  return True


def apply_variants(c: ml_collections.ConfigDict, arg: str | None, config_file: str,
                   own: dict[str, Callable[[ml_collections.ConfigDict], None]]) -> ml_collections.ConfigDict:
  """Applies the comma-separated variants of `--config=<config_file>:<arg>` in order: the common ones
  (COMMON_VARIANTS) and the config file's `own` (name -> function editing the config in place); an unknown name
  is an error listing the known ones. Returns `c`, locked."""
  for variant in filter(None, (v.strip() for v in (arg or '').split(','))):
    if apply_common_variant(c, variant):
      continue
    if variant not in own:
      raise errors.ConfigError(f'Unknown variant {variant!r} of {config_file}; known: '
                               f'{", ".join((*COMMON_VARIANTS, *own))} (comma-separated).')
    own[variant](c)
  c.lock()
  return c
