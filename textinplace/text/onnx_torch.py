"""A small ONNX-graph interpreter in PyTorch: an ONNX model as a trainable ``nn.Module``.

Floating-point initializers become ``nn.Parameter`` (frozen or not, as the caller wishes; one-element
ones, the graph's constants, always frozen), integer ones (shapes, axes) buffers;
:meth:`OnnxModule.forward` executes the nodes in the file's order (ONNX requires topological order) with
torch operations, keeping only the nodes that the requested outputs need. Only
the operators that the PP-OCRv6 recogniser uses are implemented (opset 11 semantics); any other raises
``NotImplementedError`` when the module is built, not at the first call.

No torchvision and no onnx2torch: neither imports beside the CPU torch used here.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import numpy as np
import onnx
import torch
import torch.nn.functional as F
from onnx import numpy_helper
from torch import nn


def _attributes(node: onnx.NodeProto) -> dict:
    values = {}
    for attribute in node.attribute:
        value = onnx.helper.get_attribute_value(attribute)
        values[attribute.name] = value.decode() if isinstance(value, bytes) else value
    return values


def _ints(value: torch.Tensor) -> list[int]:
    return [int(v) for v in value.reshape(-1).tolist()]


def _same_upper_pad(
    x: torch.Tensor, kernel: Sequence[int], strides: Sequence[int], dilations: Sequence[int], value: float
):
    """Pad the last two axes of x as ONNX ``auto_pad=SAME_UPPER`` does (the extra pixel at the end)."""
    pads = []
    for size, k, s, d in zip(x.shape[-2:], kernel, strides, dilations):
        total = max((math.ceil(size / s) - 1) * s + (k - 1) * d + 1 - size, 0)
        pads.append((total // 2, total - total // 2))
    (top, bottom), (left, right) = pads
    if top == bottom == left == right == 0:
        return x
    return F.pad(x, (left, right, top, bottom), value=value)


def _explicit_pads(pads: Sequence[int]) -> tuple[int, int, int, int] | None:
    """ONNX pads [top, left, bottom, right] -> F.pad order, None when symmetric (torch pads itself)."""
    top, left, bottom, right = pads
    if top == bottom and left == right:
        return None
    return (left, right, top, bottom)


def _conv(
    x, w, b=None, *, kernel_shape=None, strides=(1, 1), dilations=(1, 1), group=1, pads=(0, 0, 0, 0), auto_pad="NOTSET"
):
    kernel = kernel_shape or list(w.shape[2:])
    if auto_pad in ("SAME_UPPER", "SAME_LOWER"):
        if auto_pad == "SAME_LOWER":
            raise NotImplementedError("Conv auto_pad=SAME_LOWER")
        x = _same_upper_pad(x, kernel, strides, dilations, 0.0)
        padding = (0, 0)
    elif (explicit := _explicit_pads(pads)) is not None:
        x = F.pad(x, explicit)
        padding = (0, 0)
    else:
        padding = (pads[0], pads[1])
    return F.conv2d(x, w, b, stride=tuple(strides), padding=padding, dilation=tuple(dilations), groups=group)


def _max_pool(x, *, kernel_shape, strides=(1, 1), pads=(0, 0, 0, 0), auto_pad="NOTSET", ceil_mode=0, dilations=(1, 1)):
    if auto_pad == "SAME_UPPER":
        x = _same_upper_pad(x, kernel_shape, strides, dilations, float("-inf"))
        padding = (0, 0)
    elif (explicit := _explicit_pads(pads)) is not None:
        x = F.pad(x, explicit, value=float("-inf"))
        padding = (0, 0)
    else:
        padding = (pads[0], pads[1])
    return F.max_pool2d(x, kernel_shape, strides, padding, tuple(dilations), ceil_mode=bool(ceil_mode))


def _average_pool(
    x, *, kernel_shape, strides=(1, 1), pads=(0, 0, 0, 0), ceil_mode=0, count_include_pad=0, auto_pad="NOTSET"
):
    if auto_pad != "NOTSET" or _explicit_pads(pads) is not None:
        raise NotImplementedError("AveragePool with auto_pad or asymmetric pads")
    return F.avg_pool2d(
        x,
        kernel_shape,
        strides,
        (pads[0], pads[1]),
        ceil_mode=bool(ceil_mode),
        count_include_pad=bool(count_include_pad),
    )


def _batch_norm(x, scale, bias, mean, var, *, epsilon=1e-5, momentum=0.9):
    # inference form: the running statistics stay frozen (and out of autograd) even when the weights train
    return F.batch_norm(x, mean.detach(), var.detach(), scale, bias, training=False, eps=epsilon)


def _reduce_mean(x, *, axes=None, keepdims=1):
    axes = list(range(x.dim())) if axes is None else list(axes)
    return x.mean(dim=axes, keepdim=bool(keepdims))


def _reshape(x, shape):
    target = _ints(shape)
    target = [x.shape[i] if v == 0 else v for i, v in enumerate(target)]  # 0 copies the input's size (allowzero=0)
    return x.reshape(target)


def _slice(x, starts, ends, axes=None, steps=None):
    starts, ends = _ints(starts), _ints(ends)
    axes = _ints(axes) if axes is not None else list(range(len(starts)))
    steps = _ints(steps) if steps is not None else [1] * len(starts)
    index = [slice(None)] * x.dim()
    for start, end, axis, step in zip(starts, ends, axes, steps):
        if step < 1:
            raise NotImplementedError("Slice with a negative step")
        size = x.shape[axis]
        start = max(0, min(size, start + size if start < 0 else start))
        end = max(0, min(size, end + size if end < 0 else end))
        index[axis] = slice(start, end, step)
    return x[tuple(index)]


def _squeeze(x, *, axes=None):
    if axes is None:
        return x.squeeze()
    for axis in sorted((a % x.dim() for a in axes), reverse=True):
        x = x.squeeze(axis)
    return x


def _unsqueeze(x, *, axes):
    for axis in sorted(axes):
        x = x.unsqueeze(axis if axis >= 0 else axis + x.dim() + 1)
    return x


def _concat(*xs, axis):
    return torch.cat(xs, dim=axis)


def _hard_sigmoid(x, *, alpha=0.2, beta=0.5):
    return torch.clamp(alpha * x + beta, 0.0, 1.0)


def _softmax(x, *, axis=-1):
    return torch.softmax(x, dim=axis)  # opset 13 semantics; equal to opset 11's when axis is the last one


def _shape(x):
    return torch.tensor(list(x.shape), dtype=torch.int64)


OPS: dict[str, Callable] = {
    "Identity": lambda x: x,
    "Conv": _conv,
    "Add": torch.add,
    "Sub": torch.sub,
    "Mul": torch.mul,
    "Div": torch.div,
    "Pow": torch.pow,
    "MatMul": torch.matmul,
    "Relu": torch.relu,
    "Sigmoid": torch.sigmoid,
    "Erf": torch.erf,
    "Sqrt": torch.sqrt,
    "HardSigmoid": _hard_sigmoid,
    "MaxPool": _max_pool,
    "AveragePool": _average_pool,
    "BatchNormalization": _batch_norm,
    "ReduceMean": _reduce_mean,
    "Concat": _concat,
    "Softmax": _softmax,
    "Shape": _shape,
    "Slice": _slice,
    "Squeeze": _squeeze,
    "Unsqueeze": _unsqueeze,
    "Reshape": _reshape,
    "Transpose": lambda x, *, perm: x.permute(*perm),
}


class OnnxModule(nn.Module):
    """An ONNX graph as an ``nn.Module``.

    Args:
        model: the loaded ONNX model (one image-like input is the common case; several are allowed).
        outputs: the tensor names :meth:`forward` returns by default (any node output of the graph;
            default: the graph's outputs).
        trainable: whether the floating-point initializers require gradients.

    Raises:
        NotImplementedError: the graph uses an operator that :data:`OPS` lacks.
        KeyError: a requested output is not produced by any node.
    """

    def __init__(self, model: onnx.ModelProto, outputs: Sequence[str] | None = None, trainable: bool = False):
        super().__init__()
        graph = model.graph
        missing = sorted({n.op_type for n in graph.node} - set(OPS))
        if missing:
            raise NotImplementedError(f"ONNX operators without a torch form here: {missing}")
        self.input_names = [i.name for i in graph.input if i.name not in {t.name for t in graph.initializer}]
        self.default_outputs = list(outputs or [o.name for o in graph.output])
        self._slots: dict[str, str] = {}  # ONNX tensor name -> attribute name on this module
        self.params = nn.ParameterDict()
        for number, tensor in enumerate(graph.initializer):
            array = numpy_helper.to_array(tensor)
            slot = f"t{number}"
            self._slots[tensor.name] = slot
            if np.issubdtype(array.dtype, np.floating):
                # one-element initializers are the graph's constants (exponents, epsilons): never trained
                learnable = trainable and array.size > 1
                self.params[slot] = nn.Parameter(torch.from_numpy(array.copy()).float(), requires_grad=learnable)
            else:
                self.register_buffer(slot, torch.from_numpy(array.astype(np.int64)), persistent=True)
        self._nodes = [(n.op_type, list(n.input), list(n.output), _attributes(n)) for n in graph.node]
        self._producers = {out: i for i, (_, _, outs, _) in enumerate(self._nodes) for out in outs}
        for name in self.default_outputs:
            if name not in self._producers:
                raise KeyError(f"{name!r} is not produced by any node of the graph")
        self._plans: dict[tuple[str, ...], list[int]] = {}

    def initializer(self, name: str) -> torch.Tensor:
        """The tensor (parameter or buffer) that holds the ONNX initializer ``name``."""
        slot = self._slots[name]
        return self.params[slot] if slot in self.params else getattr(self, slot)

    def _plan(self, outputs: tuple[str, ...]) -> list[int]:
        """Indices of the nodes that ``outputs`` depend on, in graph order."""
        if outputs not in self._plans:
            needed, stack = set(), [self._producers[o] for o in outputs]
            while stack:
                index = stack.pop()
                if index in needed:
                    continue
                needed.add(index)
                stack.extend(self._producers[i] for i in self._nodes[index][1] if i in self._producers)
            self._plans[outputs] = sorted(needed)
        return self._plans[outputs]

    def forward(self, *inputs: torch.Tensor, outputs: Sequence[str] | None = None) -> dict[str, torch.Tensor]:
        """Run the graph; returns {name: tensor} for ``outputs`` (default: those given at construction)."""
        if len(inputs) != len(self.input_names):
            raise ValueError(f"expected {len(self.input_names)} input(s) {self.input_names}, got {len(inputs)}")
        wanted = tuple(outputs or self.default_outputs)
        for name in wanted:
            if name not in self._producers:
                raise KeyError(f"{name!r} is not produced by any node of the graph")
        values: dict[str, torch.Tensor] = dict(zip(self.input_names, inputs))
        for index in self._plan(wanted):
            op_type, input_names, output_names, attributes = self._nodes[index]
            args = [values[n] if n in values else self.initializer(n) if n else None for n in input_names]
            values[output_names[0]] = OPS[op_type](*args, **attributes)
        return {name: values[name] for name in wanted}
