"""A faster backbone (issue 15): configs/default.py with a patch stem and 1x1 fusions.

The LiDAR and map streams start with a 2 x 2 patch embedding (`model.input_patch = 2`, no
convolution at the 0.5 m input grid), the header's first conv and the detection neck and
head convs are 1x1. `python -m ilvm_jax.bench train_step --config patch_stem --compare
default` times both in one process. At equal steps it detects worse than the default
(docs/results.md, "Train-step throughput: the patch stem"), so it is not the default.
"""
from configs import default


def get_config():
  c = default.get_config()
  m = c.model
  m.input_patch = 2
  m.lidar_layers = (1, 2, 2)
  m.lidar_filters = (32, 64, 96)
  m.map_layers = (1, 1, 1)
  m.map_filters = (16, 32, 48)
  m.strides = (1, 2, 2)
  m.header_kernels = (1, 3)
  m.det_neck_kernel = 1
  m.det_head_kernel = 1
  return c
