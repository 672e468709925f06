"""Records the original NeRF-Det's modules' outputs under seeded weights, for tests/test_convert.py.

Run at development time, with PyTorch and the original's source (neither is a dependency of this project):

  git --git-dir=$MIRROR archive HEAD | tar -x -C $NERFDET_SRC     # github facebookresearch/NeRF-Det
  PYTHONPATH=.:$HARNESS $TORCH_PYTHON tools/original_parity.py --out=tests/data/original_parity

$HARNESS holds `official_loader.py`, which imports the original's pure-torch modules (`FastIndoorImVoxelNeck`,
`ScanNetImVoxelHeadV2`, `VanillaNeRFRadianceField`) unmodified behind stand-ins for the mmcv / mmdet imports it
does not need. The backbone and FPN come from mmdet, which the original's repository does not carry; they are
rebuilt here in torch with mmdet's names and computation (ResNet-50 'pytorch' style, stride on the 3x3 conv,
BatchNorm in eval mode; FPN laterals, nearest top-down sums, the P2 output convolution).

The shell module holds every sub-module of the original's `nerfdet` under its attribute names (`backbone`,
`neck`, `neck_3d`, `bbox_head`, `nerf_mlp`, `mapping`, and the unused `cov`, `mean_mapping`, `cov_mapping`,
`mapping_2d`), so its state dict has the released checkpoints' keys. Every weight and BatchNorm statistic is set
from `nerfdet_jax.seeded_weights` (the fixture stores the seed, not the weights); the positional encoders'
constant buffers keep their values. Written:

  keys.json    {key: shape} of the whole state dict, the seed, the original's commit; the R101 backbone's keys
  parity.npz   inputs and outputs: P2 of the backbone + FPN on an image batch; the 3D neck + head on a volume
               (centerness, distances, logits per level); `mapping` on features; the NeRF MLP's colour and
               density on points, statistics and directions; and the encoders' buffers
  bare.pth, mmcv.pth, torch_files.npz
               small files written by torch.save for the reader `nerfdet_jax.torch_files`: a bare state dict and
               an mmcv checkpoint ({'meta', 'state_dict', 'optimizer'}) of tensors in every layout the reader
               must handle (views with strides and offsets into one storage, float16, bfloat16, int64, bool, 0-d,
               a Parameter), and their values
"""

import argparse
import collections
import json
import os

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

import official_loader  # from the harness folder on PYTHONPATH
from nerfdet_jax import seeded_weights

SEED = 20261216


class Bottleneck(nn.Module):
  expansion = 4

  def __init__(self, inplanes, planes, stride, downsample):
    super().__init__()
    self.conv1 = nn.Conv2d(inplanes, planes, 1, bias=False)
    self.bn1 = nn.BatchNorm2d(planes)
    self.conv2 = nn.Conv2d(planes, planes, 3, stride, 1, bias=False)
    self.bn2 = nn.BatchNorm2d(planes)
    self.conv3 = nn.Conv2d(planes, planes * 4, 1, bias=False)
    self.bn3 = nn.BatchNorm2d(planes * 4)
    self.downsample = downsample

  def forward(self, x):
    out = F.relu(self.bn1(self.conv1(x)))
    out = F.relu(self.bn2(self.conv2(out)))
    out = self.bn3(self.conv3(out))
    identity = x if self.downsample is None else self.downsample(x)
    return F.relu(out + identity)


class ResNet(nn.Module):
  """mmdet's ResNet (style 'pytorch') under its state-dict names; returns C2..C5."""

  def __init__(self, blocks=(3, 4, 6, 3)):
    super().__init__()
    self.conv1 = nn.Conv2d(3, 64, 7, 2, 3, bias=False)
    self.bn1 = nn.BatchNorm2d(64)
    inplanes = 64
    for stage, (count, planes, stride) in enumerate(zip(blocks, (64, 128, 256, 512), (1, 2, 2, 2)), start=1):
      layers = []
      for index in range(count):
        s = stride if index == 0 else 1
        down = None
        if index == 0:
          down = nn.Sequential(nn.Conv2d(inplanes, planes * 4, 1, s, bias=False), nn.BatchNorm2d(planes * 4))
        layers.append(Bottleneck(inplanes, planes, s, down))
        inplanes = planes * 4
      setattr(self, f'layer{stage}', nn.Sequential(*layers))

  def forward(self, x):
    x = F.max_pool2d(F.relu(self.bn1(self.conv1(x))), 3, 2, 1)
    outs = []
    for stage in range(1, 5):
      x = getattr(self, f'layer{stage}')(x)
      outs.append(x)
    return outs


class ConvModule(nn.Module):
  def __init__(self, cin, cout, k):
    super().__init__()
    self.conv = nn.Conv2d(cin, cout, k, padding=k // 2)

  def forward(self, x):
    return self.conv(x)


class FPN(nn.Module):
  """mmdet's FPN (4 inputs, 4 outputs, nearest top-down); only P2 is returned, as the original uses only it."""

  def __init__(self, in_channels=(256, 512, 1024, 2048), out_channels=256):
    super().__init__()
    self.lateral_convs = nn.ModuleList(ConvModule(c, out_channels, 1) for c in in_channels)
    self.fpn_convs = nn.ModuleList(ConvModule(out_channels, out_channels, 3) for _ in in_channels)

  def forward(self, inputs):
    laterals = [conv(x) for conv, x in zip(self.lateral_convs, inputs)]
    for i in range(len(laterals) - 1, 0, -1):
      laterals[i - 1] = laterals[i - 1] + F.interpolate(laterals[i], size=laterals[i - 1].shape[2:], mode='nearest')
    return [self.fpn_convs[0](laterals[0])]


class Shell(nn.Module):
  """The original `nerfdet`'s sub-modules under its attribute names (nerfdet.py __init__, R50 low-res config)."""

  def __init__(self, ns):
    super().__init__()
    self.backbone = ResNet()
    self.neck = FPN()
    self.neck_3d = ns.neck.FastIndoorImVoxelNeck(in_channels=256, n_blocks=[1, 1, 1], out_channels=128)
    self.bbox_head = ns.head.ScanNetImVoxelHeadV2(n_classes=18, n_channels=128, n_reg_outs=6, n_scales=3,
                                                  limit=27, centerness_topk=18)
    feature_dim = 256 // 4
    self.nerf_mlp = ns.nerf_mlp.VanillaNeRFRadianceField(net_depth=4, net_width=256, skip_layer=3,
                                                         feature_dim=feature_dim + 6, net_depth_condition=1,
                                                         net_width_condition=128)
    self.cov = nn.Sequential(nn.Conv3d(256, 256, 3, padding=1), nn.ReLU(), nn.Conv3d(256, 256, 3, padding=1),
                             nn.ReLU(), nn.Conv3d(256, 1, 1))
    self.mean_mapping = nn.Sequential(nn.Conv3d(256, feature_dim // 2, 1))
    self.cov_mapping = nn.Sequential(nn.Conv3d(256, feature_dim // 2, 1))
    self.mapping = nn.Sequential(nn.Linear(256, feature_dim // 2))
    self.mapping_2d = nn.Sequential(nn.Conv2d(256, feature_dim // 2, 1))
    # What `nerfdet.extract_feat` reads besides the modules (the released R50 config's values).
    self.head_2d = None
    self.n_voxels, self.voxel_size = [40, 40, 16], [.16, .16, .2]
    self.nerf_mode, self.nerf_density, self.render_testing = 'image', True, False
    self.aabb, self.near_far_range = ([-2.7, -2.7, -0.78], [3.7, 3.7, 1.78]), [0.2, 8.0]
    self.N_samples, self.N_rand, self.nerf_sample_view = 64, 2048, 20
    self.projector = ns.projection.Projector()
    self._compute_projection = ns.nerfdet.nerfdet._compute_projection


def _constant(key: str) -> bool:
  return key.endswith('num_batches_tracked') or key.endswith('.scales')


MEAN = np.array([123.675, 116.28, 103.53])
STD = np.array([58.395, 57.12, 57.375])
SCENE = 'tests/data/scannet_real_mini/posed_images/scene0000_00'
FRAMES = ('00000', '00011', '00102')


def scannet_views():
  """The real frames resized as the original's pipeline does (keep ratio to 320 x 239, bilinear), their poses in
  the axis-aligned frame and the colour intrinsic, plus a view that sees no voxel (frame 00000 turned around) and
  one more (frame 00011's image 0.3 m aside), so that voxels are seen by 0 to 3 views."""
  import cv2  # pylint: disable=import-outside-toplevel
  align = np.load('tests/data/scannet_real_mini/scannet_instance_data/scene0000_00_axis_align_matrix.npy')
  intrinsic = np.loadtxt(os.path.join(SCENE, 'intrinsic.txt'))
  images, cam2world = [], []
  for frame in FRAMES:
    bgr = cv2.imread(os.path.join(SCENE, frame + '.jpg'))
    images.append(cv2.cvtColor(cv2.resize(bgr, (320, 239), interpolation=cv2.INTER_LINEAR), cv2.COLOR_BGR2RGB))
    cam2world.append(align @ np.loadtxt(os.path.join(SCENE, frame + '.txt')))
  away = cam2world[0].copy()
  away[:3, :3] = away[:3, :3] @ np.diag([-1.0, 1.0, -1.0])     # rotated 180 degrees about the camera's y axis
  images.append(images[0][::-1].copy())
  cam2world.append(away)
  aside = cam2world[1].copy()
  aside[:3, 3] += np.array([0.3, -0.2, 0.0])
  images.append(images[1][:, ::-1].copy())
  cam2world.append(aside)
  return np.stack(images), np.stack(cam2world), intrinsic


def extract_feat_case(shell, ns, data):
  """The original's `extract_feat` (test mode) on the real frames: the lifted volume (captured at the 3D neck's
  input), the view counts, the voxel opacity (captured at the G-MLP's density), the head's outputs per level; and
  `render_rays_func` on fixed rays of a target camera (deterministic samples): colour, depth, ray mask, and the
  photometric and depth loss terms of those rays; the head's loss terms on the scene's boxes."""
  images, cam2world, intrinsic = scannet_views()
  world2cam = np.linalg.inv(cam2world).astype(np.float32)
  padded = np.zeros((len(images), 240, 320, 3), np.float32)
  normalized = (images.astype(np.float32) - MEAN.astype(np.float32)) * (1.0 / STD).astype(np.float32)
  padded[:, :239] = normalized
  denorm = np.floor(np.clip(padded * STD.astype(np.float32) + MEAN.astype(np.float32), 0, 255))[..., ::-1] / 255.0
  origin = np.array([-2.6, -2.6, 0.5], np.float32)          # where frames 00000 and 00011 overlap
  img_meta = dict(lidar2img=dict(intrinsic=intrinsic.astype(np.float32), extrinsic=list(world2cam), origin=origin),
                  ori_shape=(968, 1296, 3), img_shape=(239, 320, 3), pad_shape=(240, 320, 3))
  img = torch.from_numpy(padded.transpose(0, 3, 1, 2)[None].copy())
  denorm_t = torch.from_numpy(denorm.transpose(0, 3, 1, 2)[None].astype(np.float32).copy())
  captured = {}
  query_density = shell.nerf_mlp.query_density

  def record_density(x, features=None):
    captured['density'] = query_density(x, features)
    return captured['density']

  shell.nerf_mlp.query_density = record_density
  hook = shell.neck_3d.register_forward_pre_hook(lambda module, args: captured.setdefault('volume', args[0]))
  empty = torch.zeros(1, 1, 3)
  ray_batch = dict(ray_o=empty, ray_d=empty, gt_rgb=empty, gt_depth=[], nerf_sizes=None, denorm_images=denorm_t)
  levels, valids, _, _, _ = ns.nerfdet.nerfdet.extract_feat(shell, img, [img_meta], 'test', ray_batch=ray_batch)
  hook.remove()
  del shell.nerf_mlp.query_density
  centerness, distances, logits = shell.bbox_head(levels)
  head_loss_case(shell, levels, valids, img_meta, data)
  data['scene_images'], data['scene_intrinsic'] = images, intrinsic.astype(np.float32)
  data['scene_world2cam'], data['scene_origin'] = world2cam, origin
  # The fixture keeps the 256-channel volume and the finest level's outputs at 2048 fixed voxels (flat x-major
  # indices into the 40 x 40 x 16 grid), everything else whole.
  index = np.sort(np.random.default_rng(1).choice(40 * 40 * 16, 2048, replace=False))
  data['scene_index'] = index
  data['scene_volume'] = captured['volume'][0].reshape(256, -1)[:, index].numpy()
  data['scene_count'] = valids[0, 0].numpy().astype(np.float32)  # [40, 40, 16]
  data['scene_alpha'] = (1 - torch.exp(-captured['density'])).reshape(40, 40, 16).numpy()
  for level in range(3):
    keep = (lambda x: x.reshape(x.shape[0], -1)[:, index]) if level == 0 else (lambda x: x)
    data[f'scene_ctr_{level}'] = keep(centerness[level][0].numpy())
    data[f'scene_reg_{level}'] = keep(distances[level][0].numpy())
    data[f'scene_cls_{level}'] = keep(logits[level][0].numpy())

  # Rays: a target camera between frames 00000 and 00011, every 8th pixel of the margin-10 crop.
  target = cam2world[1].copy()
  target[:3, 3] = 0.5 * (cam2world[0][:3, 3] + cam2world[1][:3, 3])
  k = intrinsic.copy()
  k[:2] /= 968 / 239
  px, py = np.meshgrid(np.arange(10, 310, 8, dtype=np.float32), np.arange(10, 230, 8, dtype=np.float32))
  camera = np.stack([(px + 0.5 - k[0, 2]) / k[0, 0], (py + 0.5 - k[1, 2]) / k[1, 1], np.ones_like(px)], -1)
  directions = (camera.reshape(-1, 3) @ target[:3, :3].T).astype(np.float32)
  origins = np.repeat(target[None, :3, 3], len(directions), 0).astype(np.float32)
  p2 = shell.neck(shell.backbone(img[0]))[0][:, :, :59, :80]
  mapped = shell.mapping(p2.permute(0, 2, 3, 1)).permute(0, 3, 1, 2).contiguous()
  out = ns.render_ray.render_rays_func(
      torch.from_numpy(origins), torch.from_numpy(directions), None, None, mapped, denorm_t[0], shell.aabb,
      shell.near_far_range, 64, 2048, shell.nerf_mlp, img_meta, shell.projector, 'image', 20, det=True,
      is_train=False)['outputs_coarse']
  data['ray_target_cam2world'], data['ray_pixels'] = target.astype(np.float32), np.stack([px, py], -1).reshape(-1, 2)
  data['ray_origins'], data['ray_directions'] = origins, directions
  data['ray_rgb'], data['ray_depth'] = out['rgb'].numpy(), out['depth'].numpy()
  data['ray_mask'] = out['mask'].numpy()
  # The NeRF loss terms as the original's nerfdet.nvs_loss_func / depth_loss_func compute them, against the
  # target colours (frame 00011's BGR round trip at the ray pixels) and a depth.
  colors = np.floor(np.clip((images[1].astype(np.float32) - MEAN.astype(np.float32)) * (1.0 / STD).astype(np.float32)
                            * STD.astype(np.float32) + MEAN.astype(np.float32), 0, 255))[..., ::-1] / 255.0
  pixels = data['ray_pixels'].astype(int)
  gt_rgb = torch.from_numpy(colors[pixels[:, 1], pixels[:, 0]].astype(np.float32))
  gt_depth = torch.from_numpy(np.random.default_rng(2).uniform(0.5, 4.0, (len(pixels), 1)).astype(np.float32))
  shell.use_nerf_mask = True
  ret = {'outputs_coarse': out, 'gt_rgb': gt_rgb, 'gt_depth': gt_depth}
  data['ray_target_rgb'], data['ray_target_depth'] = gt_rgb.numpy(), gt_depth.numpy()[:, 0]
  data['loss_nvs'] = ns.nerfdet.nerfdet.nvs_loss_func(shell, [ret])['loss_nvs'].numpy()
  data['loss_depth'] = ns.nerfdet.nerfdet.depth_loss_func(shell, [ret])['loss_depth'].numpy()
  print(f"head losses: cls {data['loss_cls']:.4f}, centerness {data['loss_centerness']:.4f}, bbox "
        f"{data['loss_bbox']:.4f} ({len(data['boxes'])} boxes)")
  print(f"scene: voxels seen by 0/1/2/3/4 views: {[int((data['scene_count'] == i).sum()) for i in range(5)]}, alpha "
        f"{data['scene_alpha'].min():.3f}-{data['scene_alpha'].max():.3f}; rays in the loss: {out['mask'].sum()} of "
        f"{len(origins)}")


NYU40_IDS = (3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 14, 16, 24, 28, 33, 34, 36, 39)   # the 18 ScanNet classes


class FocalLoss:
  """mmdet's FocalLoss(use_sigmoid, gamma 2, alpha 0.25), transcribed: the sum over locations and classes of
  -alpha (1 - p)^2 log p (the labelled class) and -(1 - alpha) p^2 log(1 - p) (every other class; label -1 marks
  background, as the CUDA kernel the original trains with reads it), divided by avg_factor."""

  def __call__(self, logits, labels, avg_factor):
    target = torch.zeros_like(logits)
    keep = labels >= 0
    target[keep.nonzero()[:, 0], labels[keep]] = 1.0
    p = torch.sigmoid(logits)
    loss = (-0.25 * (1 - p) ** 2 * F.logsigmoid(logits) * target
            - 0.75 * p ** 2 * F.logsigmoid(-logits) * (1 - target))
    return loss.sum() / avg_factor


class CenternessLoss:
  """mmdet's CrossEntropyLoss(use_sigmoid=True), transcribed: summed BCE with logits / avg_factor."""

  def __call__(self, logits, target, avg_factor):
    return F.binary_cross_entropy_with_logits(logits, target, reduction='none').sum() / avg_factor


class AxisAlignedIoULoss:
  """mmdet3d's AxisAlignedIoULoss, transcribed: 1 - IoU of (x1, y1, z1, x2, y2, z2) boxes, weighted, summed and
  divided by avg_factor."""

  def __call__(self, pred, target, weight, avg_factor):
    low = torch.maximum(pred[:, :3], target[:, :3])
    high = torch.minimum(pred[:, 3:], target[:, 3:])
    overlap = (high - low).clamp(min=0).prod(-1)
    volume = lambda b: (b[:, 3:] - b[:, :3]).prod(-1)
    iou = overlap / torch.clamp(volume(pred) + volume(target) - overlap, min=1e-6)
    return ((1 - iou) * weight).sum() / avg_factor


class Boxes:
  """The three properties of mmdet3d's DepthInstance3DBoxes the head's targets read (boxes given by gravity
  centre and size; the tensor holds the bottom centre, as mmdet3d stores depth boxes)."""

  def __init__(self, centre_size):
    self.gravity_center = centre_size[:, :3]
    bottom = centre_size.clone()
    bottom[:, 2] -= centre_size[:, 5] / 2
    self.tensor = bottom
    self.volume = centre_size[:, 3:6].prod(-1)
    self.device = centre_size.device

  def __len__(self):
    return len(self.tensor)


def head_loss_case(shell, levels, valids, img_meta, data):
  """The original head's loss (its own get_targets, level choice, top-k centerness, valid masks from the view
  counts) on the real boxes of scene0000_00 mapped to the 18 classes, with the three loss functions transcribed."""
  boxes = np.load('tests/data/scannet_real_mini/scannet_instance_data/scene0000_00_aligned_bbox.npy')
  keep = np.isin(boxes[:, 6].astype(int), NYU40_IDS)
  labels = np.array([NYU40_IDS.index(int(i)) for i in boxes[keep, 6]])
  centre_size = torch.from_numpy(boxes[keep, :6].astype(np.float32))
  head = shell.bbox_head
  head.voxel_size = shell.voxel_size
  head.loss_cls, head.loss_centerness, head.loss_bbox = FocalLoss(), CenternessLoss(), AxisAlignedIoULoss()
  centerness, distances, logits = head(levels)
  losses = head.loss(centerness, distances, logits, valids.float(), [img_meta], [Boxes(centre_size)],
                     [torch.from_numpy(labels)])
  data['boxes'], data['box_labels'] = boxes[keep, :6].astype(np.float32), labels.astype(np.int32)
  for name in ('loss_cls', 'loss_centerness', 'loss_bbox'):
    data[name] = losses[name].numpy()


def write_torch_files(out: str) -> None:
  base = torch.arange(24, dtype=torch.float32).reshape(4, 6)
  generator = torch.Generator().manual_seed(0)
  state = collections.OrderedDict()
  state['a.weight'] = base
  state['a.transposed'] = base.t()            # a strided view of the same storage
  state['a.slice'] = base[1:, 2:]             # a view at an offset
  state['b.half'] = torch.randn(3, 2, generator=generator).half()
  state['b.bfloat16'] = torch.randn(5, generator=generator).bfloat16()
  state['b.long'] = torch.tensor([1, 2, 3], dtype=torch.int64)
  state['b.scalar'] = torch.tensor(1.5)
  state['b.bool'] = torch.tensor([True, False])
  state['c.parameter'] = nn.Parameter(torch.ones(2, 2))
  torch.save(state, os.path.join(out, 'bare.pth'))
  torch.save({'meta': {'mmcv_version': '1.6.0', 'CLASSES': ('cabinet', 'bed'), 'epoch': 12, 'config': 'x = 1'},
              'state_dict': state,
              'optimizer': {'state': {0: {'exp_avg': torch.zeros(2)}}, 'param_groups': [{'lr': 1e-3}]}},
             os.path.join(out, 'mmcv.pth'))
  np.savez(os.path.join(out, 'torch_files.npz'),
           **{k: v.detach().float().numpy() if v.dtype == torch.bfloat16 else v.detach().numpy()
              for k, v in state.items()})


def main():
  parser = argparse.ArgumentParser()
  parser.add_argument('--out', default='tests/data/original_parity')
  args = parser.parse_args()
  torch.set_grad_enabled(False)
  ns = official_loader.load()
  shell = Shell(ns).eval()
  state = shell.state_dict()
  shapes = {k: tuple(v.shape) for k, v in state.items() if not _constant(k)}
  seeded = seeded_weights.seeded_state_dict(shapes, SEED)
  shell.load_state_dict({k: (torch.from_numpy(seeded[k]) if k in seeded else v) for k, v in state.items()})

  rng = np.random.default_rng(0)
  data = {}
  data['image'] = rng.standard_normal((2, 3, 64, 96)).astype(np.float32)
  data['p2'] = shell.neck(shell.backbone(torch.from_numpy(data['image'])))[0].numpy()
  data['volume'] = rng.standard_normal((1, 256, 16, 8, 8)).astype(np.float32)
  levels = shell.neck_3d(torch.from_numpy(data['volume']))
  centerness, distances, logits = shell.bbox_head(levels)
  for level in range(3):
    data[f'ctr_{level}'] = centerness[level].numpy()
    data[f'reg_{level}'] = distances[level].numpy()
    data[f'cls_{level}'] = logits[level].numpy()
  data['map_in'] = rng.standard_normal((5, 256)).astype(np.float32)
  data['map_out'] = shell.mapping(torch.from_numpy(data['map_in'])).numpy()
  data['points'] = rng.uniform(-3.0, 3.0, (64, 3)).astype(np.float32)
  data['stats'] = rng.uniform(0.0, 1.0, (64, 70)).astype(np.float32)
  data['directions'] = rng.standard_normal((64, 3)).astype(np.float32)
  rgb, sigma = shell.nerf_mlp(torch.from_numpy(data['points']), torch.from_numpy(data['directions']),
                              torch.from_numpy(data['stats']))
  data['rgb'], data['sigma'] = rgb.numpy(), sigma.numpy()[:, 0]
  data['raw_sigma'] = shell.nerf_mlp.mlp.query_density(shell.nerf_mlp.posi_encoder(
      torch.from_numpy(data['points'])), torch.from_numpy(data['stats'])).numpy()[:, 0]
  extract_feat_case(shell, ns, data)
  for key, value in state.items():
    if key.endswith('.scales'):
      data['buffer:' + key] = value.numpy()
  os.makedirs(args.out, exist_ok=True)
  np.savez_compressed(os.path.join(args.out, 'parity.npz'), **data)
  with open(os.path.join(args.out, 'keys.json'), 'w') as f:
    json.dump({'seed': SEED, 'commit': official_loader.official_commit(), 'torch': torch.__version__,
               'keys': {k: list(v.shape) for k, v in state.items()},
               'backbone_r101': {f'backbone.{k}': list(v.shape)
                                 for k, v in ResNet(blocks=(3, 4, 23, 3)).state_dict().items()}}, f, indent=1)
  write_torch_files(args.out)
  print(f'{len(state)} keys, {sum(v.numel() for v in state.values()):,} values; outputs: '
        + ', '.join(f'{k} {v.shape}' for k, v in data.items() if not k.startswith('buffer:')))


if __name__ == '__main__':
  main()
