"""DeepLab-v3+ with a MobileNetV2 encoder in torch, initialised from the DeepLab model zoo's ADE20K
weights (`../shared/models/deeplabv3-mnv2-ade20k/model.onnx`, Apache-2.0).

That ONNX file is a TFLite conversion: batch norms folded into the convolutions, weights stored int8
behind `DequantizeLinear`, atrous convolutions spelled as SpaceToDepth / conv / DepthToSpace with a
scale and offset after them. `ade20k_weights` folds all of that into one float (weight, bias) per
convolution, in the graph's order; `load_ade20k` copies them into `MobileNetDeepLab` (each shape
checked), and `tests/test_facade_model.py` checks the rebuilt network against onnxruntime's outputs
on the original graph.

The network has no batch norm (the zoo's are folded, and CPU batches are too small to re-estimate
them). `output_stride` 8 is the zoo's (atrous rates 2 and 4 in the last blocks), 16 halves the cost
of the last ten blocks; the weights are the same for both. The decoder merges the stride-4 features,
as the zoo's does. Input: NCHW RGB as x / 127.5 - 1 (MEAN, STD); output: logits at the input size
(bilinear, corners aligned, as TensorFlow's DeepLab).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

MEAN = (0.5, 0.5, 0.5)
STD = (0.5, 0.5, 0.5)
ADE20K_CLASSES = 151
# Inverted residual blocks of MobileNetV2: (expansion, output channels, stride) as the zoo builds them.
BLOCKS = [(1, 16, 1), (6, 24, 2), (6, 24, 1), (6, 32, 2), (6, 32, 1), (6, 32, 1), (6, 64, 2), (6, 64, 1),
          (6, 64, 1), (6, 64, 1), (6, 96, 1), (6, 96, 1), (6, 96, 1), (6, 160, 2), (6, 160, 1), (6, 160, 1),
          (6, 320, 1)]
LOW_LEVEL_BLOCK = 2   # the decoder takes this block's depthwise output (stride 4)


def block_strides_and_rates(output_stride: int) -> list[tuple[int, int]]:
    """(stride, dilation) of each block's depthwise conv: once the output stride is reached, a
    stride becomes a dilation for the blocks after it (TensorFlow-slim's MobileNet rule)."""
    current, rate, out = 2, 1, []
    for _, _, stride in BLOCKS:
        if current == output_stride and stride > 1:
            out.append((1, rate))
            rate *= stride
        else:
            out.append((stride, rate))
            current *= stride
    return out


def build_mobilenet_deeplab(num_classes: int, output_stride: int = 16):
    """The network (a torch.nn.Module); see the module's docstring."""
    import torch
    from torch import nn
    import torch.nn.functional as F

    def conv(cin, cout, k=1, stride=1, dilation=1, groups=1):
        return nn.Conv2d(cin, cout, k, stride, dilation * (k // 2), dilation=dilation, groups=groups, bias=True)

    class InvertedResidual(nn.Module):
        def __init__(self, cin, expansion, cout, stride, dilation):
            super().__init__()
            hidden = cin * expansion
            self.expand = conv(cin, hidden) if expansion != 1 else None
            self.depthwise = conv(hidden, hidden, 3, stride, dilation, groups=hidden)
            self.project = conv(hidden, cout)
            self.residual = stride == 1 and cin == cout

        def forward(self, x):
            y = F.relu6(self.expand(x)) if self.expand is not None else x
            depthwise = F.relu6(self.depthwise(y))
            y = self.project(depthwise)
            return (x + y if self.residual else y), depthwise

    def upsample(x, size):
        return F.interpolate(x, size=size, mode="bilinear", align_corners=True)

    class MobileNetDeepLab(nn.Module):
        def __init__(self):
            super().__init__()
            self.stem = conv(3, 32, 3, 2)
            blocks, cin = [], 32
            for (expansion, cout, _), (stride, dilation) in zip(BLOCKS, block_strides_and_rates(output_stride)):
                blocks.append(InvertedResidual(cin, expansion, cout, stride, dilation))
                cin = cout
            self.blocks = nn.ModuleList(blocks)
            self.low_level = conv(BLOCKS[LOW_LEVEL_BLOCK][0] * BLOCKS[LOW_LEVEL_BLOCK - 1][1], 48)
            self.aspp = conv(320, 256)
            self.image_pool = conv(320, 256)
            self.aspp_project = conv(512, 256)
            self.dropout = nn.Dropout(0.1)
            self.decoder = nn.ModuleList([conv(304, 304, 3, groups=304), conv(304, 256),
                                          conv(256, 256, 3, groups=256), conv(256, 256)])
            self.classifier = conv(256, num_classes)

        def forward(self, x):
            size = x.shape[2:]
            y = F.relu6(self.stem(x))
            for i, block in enumerate(self.blocks):
                y, depthwise = block(y)
                if i == LOW_LEVEL_BLOCK:
                    low = F.relu(self.low_level(depthwise))
            pooled = F.relu(self.image_pool(y.mean(dim=(2, 3), keepdim=True)))
            y = torch.cat([pooled.expand(-1, -1, y.shape[2], y.shape[3]), F.relu(self.aspp(y))], dim=1)
            y = self.dropout(F.relu(self.aspp_project(y)))
            y = torch.cat([upsample(y, low.shape[2:]), low], dim=1)
            for layer in self.decoder:
                y = F.relu(layer(y))
            return upsample(self.classifier(y), size)

    return MobileNetDeepLab()


def conv_layers(model) -> list:
    """The network's convolutions in the order the zoo's graph runs them."""
    layers = [model.stem]
    for i, block in enumerate(model.blocks):
        layers += [m for m in (block.expand, block.depthwise, block.project) if m is not None]
        if i == LOW_LEVEL_BLOCK:
            layers.append(model.low_level)
    return layers + [model.aspp, model.image_pool, model.aspp_project, *model.decoder, model.classifier]


def ade20k_weights(onnx_path: Path) -> list[tuple[np.ndarray, np.ndarray]]:
    """(weight, bias) float32 of every convolution of the zoo's graph, in order, dequantised, with
    the scale and offset that follow an atrous depthwise conv folded in."""
    import onnx
    from onnx import numpy_helper

    graph = onnx.load(str(onnx_path)).graph
    values = {i.name: numpy_helper.to_array(i) for i in graph.initializer}
    for node in graph.node:
        if node.op_type == "DequantizeLinear":
            q, scale, zero = (values[n] for n in node.input[:3])
            axis = next((a.i for a in node.attribute if a.name == "axis"), 1)
            shape = [1] * q.ndim
            if np.ndim(scale):
                shape[axis] = -1
            values[node.output[0]] = ((q.astype(np.float32) - np.reshape(zero, shape).astype(np.float32))
                                      * np.reshape(scale, shape).astype(np.float32))
    consumers: dict[str, list] = {}
    for node in graph.node:
        for name in node.input:
            consumers.setdefault(name, []).append(node)

    def after_atrous(output: str) -> tuple[np.ndarray, np.ndarray] | None:
        """The (scale, offset) of the Mul and Add after Transpose / DepthToSpace / Slice / Reshape
        that close an atrous conv; None after any other conv."""
        node = consumers[output][0]
        if node.op_type != "Transpose" or consumers[node.output[0]][0].op_type != "DepthToSpace":
            return None
        while node.op_type in ("Transpose", "DepthToSpace", "Slice", "Reshape"):
            node = consumers[node.output[0]][0]
        offset_node = consumers[node.output[0]][0]
        if node.op_type != "Mul" or offset_node.op_type != "Add":
            raise ValueError(f"{onnx_path}: an atrous conv ends in {node.op_type}, {offset_node.op_type}")
        return values[node.input[1]].ravel(), values[offset_node.input[1]].ravel()

    out = []
    for node in graph.node:
        if node.op_type != "Conv":
            continue
        weight = values[node.input[1]].astype(np.float32)
        bias = values[node.input[2]].astype(np.float32).ravel()
        folded = after_atrous(node.output[0])
        if folded is not None:
            scale, offset = folded
            weight = weight * scale[:, None, None, None]
            bias = bias * scale + offset
        out.append((weight, bias))
    return out


def load_ade20k(model, onnx_path: Path, weights: list[tuple[np.ndarray, np.ndarray]] | None = None) -> None:
    """Copy the zoo's ADE20K weights (`ade20k_weights(onnx_path)` unless given) into every
    convolution of `model` (151 ADE20K classes: the classifier too when its shape matches, else it
    is left as it is)."""
    import torch
    layers = conv_layers(model)
    weights = ade20k_weights(onnx_path) if weights is None else weights
    if len(weights) != len(layers):
        raise ValueError(f"{onnx_path}: {len(weights)} convolutions, the network has {len(layers)}")
    with torch.no_grad():
        for i, (layer, (weight, bias)) in enumerate(zip(layers, weights)):
            if layer is model.classifier and tuple(layer.weight.shape) != weight.shape:
                continue
            if tuple(layer.weight.shape) != weight.shape:
                raise ValueError(f"{onnx_path}: convolution {i} has weights {weight.shape}, "
                                 f"the network's has {tuple(layer.weight.shape)}")
            layer.weight.copy_(torch.from_numpy(weight))
            layer.bias.copy_(torch.from_numpy(bias))


def init_head_from_ade20k(model, classifier: tuple[np.ndarray, np.ndarray], ade_classes_of: dict[int, list[int]]) -> None:
    """Our classifier from the zoo's (`classifier`: its (weight, bias), the last of
    `ade20k_weights`): the row of class c is the mean of the rows of its ADE20K classes
    (`ade_classes_of[c]`); a class with none (unlabeled) gets a large negative bias."""
    import torch
    weight, bias = classifier
    weight = weight[:, :, 0, 0]
    with torch.no_grad():
        for c in range(model.classifier.out_channels):
            ade = ade_classes_of.get(c, [])
            if ade:
                model.classifier.weight[c, :, 0, 0] = torch.from_numpy(weight[ade].mean(axis=0))
                model.classifier.bias[c] = float(bias[ade].mean())
            else:
                model.classifier.weight[c].zero_()
                model.classifier.bias[c] = -20.0
