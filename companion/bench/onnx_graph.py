"""The prediction model as an ONNX graph, built node by node with ``onnx.helper``.

No torch export: the graph is written from the model file's arrays, so ONNX Runtime runs
exactly the weights the compiled predictor runs. Physical units in and out, like
``Predictor.predict``: standardize, the hidden layers (the RNN unrolled over the window's
``n_hist`` steps with MatMul/Add/Selu, the LSTM as ONNX's LSTM operator, the NN as a stack of
dense layers), the output layer, destandardize. The batch dimension is dynamic.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import onnx
from numpy.typing import NDArray
from onnx import TensorProto, helper, numpy_helper

from companion.errors import CompanionError
from companion.model.format import Model
from companion.model.reference import SELU_ALPHA, SELU_LAMBDA

INPUT_NAME = "windows"
OUTPUT_NAME = "prediction"
# Opset 17 is old enough for every onnxruntime >= 1.14 and has everything used here.
OPSET = 17
# IR version 8 goes with opset 17; onnxruntime rejects files newer than it knows.
IR_VERSION = 8


class OnnxGraphError(CompanionError):
    """The model cannot be expressed as an ONNX graph by this builder."""


class _Graph:
    """Collects nodes and constant tensors under unique names."""

    def __init__(self) -> None:
        self.nodes: list[onnx.NodeProto] = []
        self.initializers: list[onnx.TensorProto] = []
        self._count = 0

    def name(self, stem: str) -> str:
        self._count += 1
        return f"{stem}_{self._count}"

    def const(self, stem: str, value: NDArray[Any]) -> str:
        name = self.name(stem)
        self.initializers.append(numpy_helper.from_array(np.asarray(value), name))
        return name

    def op(self, op_type: str, inputs: list[str], n_out: int = 1, **attrs: Any) -> list[str]:
        outs = [self.name(op_type.lower()) for _ in range(n_out)]
        self.nodes.append(helper.make_node(op_type, inputs, outs, **attrs))
        return outs

    def op1(self, op_type: str, inputs: list[str], **attrs: Any) -> str:
        return self.op(op_type, inputs, **attrs)[0]


def _activate(g: _Graph, x: str, activation: str) -> str:
    if activation == "selu":
        return g.op1("Selu", [x], alpha=SELU_ALPHA, gamma=SELU_LAMBDA)
    return x


def _f32(a: NDArray[Any]) -> NDArray[np.float32]:
    return np.ascontiguousarray(a, dtype=np.float32)


def _rnn_layers(g: _Graph, model: Model, x: str) -> str:
    """Elman SELU RNN unrolled over the window; returns the last step's (B, n) state."""
    n_hist = model.n_hist
    # Layer 0: the input projection of all steps is one (B, T, 6) @ (6, n) MatMul, then each
    # step is picked out; deeper layers take their inputs step by step.
    steps: list[str] = []
    for index, layer in enumerate(model.layers):
        assert layer.W_rec is not None
        W_in_T = g.const(f"l{index}_W_in_T", _f32(layer.W_in.T))
        W_rec_T = g.const(f"l{index}_W_rec_T", _f32(layer.W_rec.T))
        b = g.const(f"l{index}_b", _f32(layer.b))
        if index == 0:
            projected = g.op1("Add", [g.op1("MatMul", [x, W_in_T]), b])
            inputs_proj = [
                g.op1("Gather", [projected, g.const("step", np.array(s, np.int64))], axis=1)
                for s in range(n_hist)
            ]
        else:
            inputs_proj = [g.op1("Add", [g.op1("MatMul", [h, W_in_T]), b]) for h in steps]
        h_prev: str | None = None
        outs: list[str] = []
        for s in range(n_hist):
            z = inputs_proj[s]
            if h_prev is not None:  # the initial state is zero: its product is skipped
                z = g.op1("Add", [z, g.op1("MatMul", [h_prev, W_rec_T])])
            h_prev = _activate(g, z, model.activation)
            outs.append(h_prev)
        steps = outs
    return steps[-1]


def _lstm_layers(g: _Graph, model: Model, x: str) -> str:
    """Stacked ONNX LSTM operators; returns the last layer's final (B, n) state."""
    # ONNX LSTM wants (T, B, in) and gates in the order i, o, f, c; the file has i, f, g, o.
    seq = g.op1("Transpose", [x], perm=[1, 0, 2])
    h_last = ""
    for index, layer in enumerate(model.layers):
        assert layer.W_rec is not None
        n = model.hidden[index]
        order = np.concatenate([np.arange(k * n, (k + 1) * n) for k in (0, 3, 1, 2)])
        W = g.const(f"l{index}_W", _f32(layer.W_in[order][None]))
        R = g.const(f"l{index}_R", _f32(layer.W_rec[order][None]))
        # the file keeps the sum of the two biases: all of it goes to Wb, Rb is zero
        B = g.const(f"l{index}_B", _f32(np.concatenate([layer.b[order], np.zeros(4 * n)])[None]))
        y, y_h = g.op("LSTM", [seq, W, R, B], n_out=2, hidden_size=n)
        seq = g.op1("Squeeze", [y, g.const("axis1", np.array([1], np.int64))])
        h_last = g.op1("Squeeze", [y_h, g.const("axis0", np.array([0], np.int64))])
    return h_last


def _nn_layers(g: _Graph, model: Model, x: str) -> str:
    """Dense layers over (u[t], X[t-1], ..., X[t-n_hist]) (reference.nn_inputs)."""
    n_hist = model.n_hist
    last = g.op1(
        "Gather", [x, g.const("last_step", np.array(n_hist - 1, np.int64))], axis=1
    )  # (B, 6)
    u_t = g.op1(
        "Slice",
        [
            last,
            g.const("zero", np.array([0], np.int64)),
            g.const("one", np.array([1], np.int64)),
            g.const("axis1", np.array([1], np.int64)),
        ],
    )  # (B, 1)
    newest_first = g.op1(
        "Gather", [x, g.const("reverse", np.arange(n_hist - 1, -1, -1, dtype=np.int64))], axis=1
    )
    past = g.op1(
        "Slice",
        [
            newest_first,
            g.const("one", np.array([1], np.int64)),
            g.const("six", np.array([6], np.int64)),
            g.const("axis2", np.array([2], np.int64)),
        ],
    )  # (B, T, 5)
    flat = g.op1("Flatten", [past], axis=1)  # (B, 5 T)
    h = g.op1("Concat", [u_t, flat], axis=1)
    for index, layer in enumerate(model.layers):
        W_T = g.const(f"l{index}_W_T", _f32(layer.W_in.T))
        b = g.const(f"l{index}_b", _f32(layer.b))
        h = _activate(g, g.op1("Add", [g.op1("MatMul", [h, W_T]), b]), model.activation)
    return h


def build_onnx_model(model: Model) -> onnx.ModelProto:
    """The model as a checked ONNX graph: float32 (batch, n_hist, 6) in, (batch, 4) out.

    Args:
        model: any architecture of the model file (RNN, LSTM or NN, any layer count).

    Returns:
        An ``onnx.ModelProto`` with input ``windows`` and output ``prediction`` in physical
        units, the batch dimension named ``batch``.

    Raises:
        OnnxGraphError: the architecture is not one this builder knows.
    """
    g = _Graph()
    x_std = g.op1(
        "Div",
        [
            g.op1("Sub", [INPUT_NAME, g.const("x_mean", _f32(model.x_mean))]),
            g.const("x_std", _f32(model.x_std)),
        ],
    )
    if model.arch == "rnn":
        h = _rnn_layers(g, model, x_std)
    elif model.arch == "lstm":
        h = _lstm_layers(g, model, x_std)
    elif model.arch == "nn":
        h = _nn_layers(g, model, x_std)
    else:
        raise OnnxGraphError(f"no ONNX graph for architecture {model.arch!r}")
    out_W_T = g.const("out_W_T", _f32(model.out_W.T))
    y = g.op1("Add", [g.op1("MatMul", [h, out_W_T]), g.const("out_b", _f32(model.out_b))])
    y = _activate(g, y, model.output_activation)
    y = g.op1("Mul", [y, g.const("y_std", _f32(model.y_std))])
    g.nodes.append(
        helper.make_node("Add", [y, g.const("y_mean", _f32(model.y_mean))], [OUTPUT_NAME])
    )
    graph = helper.make_graph(
        g.nodes,
        f"companion_{model.arch}_{'x'.join(map(str, model.hidden))}",
        [helper.make_tensor_value_info(INPUT_NAME, TensorProto.FLOAT, ["batch", model.n_hist, 6])],
        [helper.make_tensor_value_info(OUTPUT_NAME, TensorProto.FLOAT, ["batch", 4])],
        initializer=g.initializers,
    )
    onnx_model = helper.make_model(
        graph,
        opset_imports=[helper.make_opsetid("", OPSET)],
        producer_name="companion.bench.onnx_graph",
        ir_version=IR_VERSION,
    )
    onnx.checker.check_model(onnx_model, full_check=True)
    return onnx_model
