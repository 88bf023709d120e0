"""The default model before the patch stem (issue 15): the reference of
`python -m ilvm_jax.bench train_step --compare baseline_conv`.

configs/default.py with a LiDAR / map stream that starts with convolutions at the 0.5 m input
grid and 3x3 convs in the header, the detection neck and the detection head. Same data,
training and evaluation keys.
"""
from configs import default


def get_config():
  c = default.get_config()
  m = c.model
  m.input_patch = 1
  m.lidar_layers = (1, 1, 2, 2)
  m.lidar_filters = (16, 32, 64, 96)
  m.map_layers = (1, 1, 1, 1)
  m.map_filters = (8, 16, 32, 48)
  m.strides = (1, 2, 2, 2)
  m.header_kernels = (3, 3)
  m.det_neck_kernel = 3
  m.det_head_kernel = 3
  return c
