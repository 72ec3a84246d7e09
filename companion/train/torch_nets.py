"""The three architectures in torch, matching the C kernels and the model file exactly.

torch has no SELU Elman RNN (``torch.nn.RNN`` offers tanh and relu only), so the RNN and the
NN are written out by hand; the LSTM is ``torch.nn.LSTM``, whose cell and gate order (i, f, g,
o) the file format follows. Inputs and outputs are standardized, as in the file. Only the
``train`` extra (and the tests and benchmarks) import this module: inference never needs it.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from companion.model.format import Layer, Model


def _param(a: np.ndarray) -> nn.Parameter:
    return nn.Parameter(torch.from_numpy(np.array(a, dtype=np.float32)))


def _act(x: torch.Tensor, name: str) -> torch.Tensor:
    return torch.selu(x) if name == "selu" else x


class PredictionNet(nn.Module):
    """Standardized windows (B, n_hist, 6) to standardized outputs (B, 4)."""

    def __init__(self, model: Model) -> None:
        super().__init__()
        self.arch = model.arch
        self.activation = model.activation
        self.output_activation = model.output_activation
        self.hidden = tuple(model.hidden)
        self.W_in = nn.ParameterList()
        self.W_rec = nn.ParameterList()
        self.b = nn.ParameterList()
        self.lstm: nn.LSTM | None = None
        if model.arch == "lstm":
            if len(set(model.hidden)) != 1:
                raise ValueError("torch.nn.LSTM needs every layer the same width")
            n = model.hidden[0]
            self.lstm = nn.LSTM(6, n, num_layers=len(model.hidden), batch_first=True)
            with torch.no_grad():
                for i, layer in enumerate(model.layers):
                    assert layer.W_rec is not None
                    getattr(self.lstm, f"weight_ih_l{i}").copy_(torch.from_numpy(layer.W_in))
                    getattr(self.lstm, f"weight_hh_l{i}").copy_(torch.from_numpy(layer.W_rec))
                    # the file stores the sum of PyTorch's two biases
                    getattr(self.lstm, f"bias_ih_l{i}").copy_(torch.from_numpy(layer.b))
                    getattr(self.lstm, f"bias_hh_l{i}").zero_()
        else:
            for layer in model.layers:
                self.W_in.append(_param(layer.W_in))
                self.b.append(_param(layer.b))
                if layer.W_rec is not None:
                    self.W_rec.append(_param(layer.W_rec))
        self.out_W = _param(model.out_W)
        self.out_b = _param(model.out_b)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.arch == "lstm":
            assert self.lstm is not None
            seq, _ = self.lstm(x)
            h = seq[:, -1, :]
        elif self.arch == "nn":
            # (u[t], X[t-1], ..., X[t-n_hist]), as companion.model.reference.nn_inputs
            u_t = x[:, -1, :1]
            past = torch.flip(x[:, :, 1:], dims=[1]).reshape(x.shape[0], -1)
            h = torch.cat([u_t, past], dim=1)
            for W, b in zip(self.W_in, self.b, strict=True):
                h = _act(h @ W.T + b, self.activation)
        else:
            seq = x
            for W_in, W_rec, b in zip(self.W_in, self.W_rec, self.b, strict=True):
                h = torch.zeros(x.shape[0], W_rec.shape[1], dtype=x.dtype)
                outs = []
                for s in range(seq.shape[1]):
                    h = _act(seq[:, s, :] @ W_in.T + h @ W_rec.T + b, self.activation)
                    outs.append(h)
                seq = torch.stack(outs, dim=1)
            h = seq[:, -1, :]
        return _act(h @ self.out_W.T + self.out_b, self.output_activation)

    def layers(self) -> tuple[Layer, ...]:
        """The hidden layers as file arrays (for export)."""
        out: list[Layer] = []
        if self.lstm is not None:
            for i in range(len(self.hidden)):
                W_in = getattr(self.lstm, f"weight_ih_l{i}").detach().numpy().copy()
                W_rec = getattr(self.lstm, f"weight_hh_l{i}").detach().numpy().copy()
                b = (
                    (getattr(self.lstm, f"bias_ih_l{i}") + getattr(self.lstm, f"bias_hh_l{i}"))
                    .detach()
                    .numpy()
                )
                out.append(Layer(W_in=W_in, W_rec=W_rec, b=b))
            return tuple(out)
        for i, (W, b) in enumerate(zip(self.W_in, self.b, strict=True)):
            W_rec = self.W_rec[i].detach().numpy().copy() if self.arch == "rnn" else None
            out.append(
                Layer(W_in=W.detach().numpy().copy(), b=b.detach().numpy().copy(), W_rec=W_rec)
            )
        return tuple(out)


class PhysicalPredictor(nn.Module):
    """A PredictionNet wrapped in the model's standardization: physical in, physical out."""

    def __init__(self, model: Model) -> None:
        super().__init__()
        self.net = PredictionNet(model)
        # plain tensors (not buffers): the module is for inference and comparison only
        self.x_mean = torch.from_numpy(model.x_mean.copy())
        self.x_std = torch.from_numpy(model.x_std.copy())
        self.y_mean = torch.from_numpy(model.y_mean.copy())
        self.y_std = torch.from_numpy(model.y_std.copy())

    def forward(self, windows: torch.Tensor) -> torch.Tensor:
        y: torch.Tensor = self.net((windows - self.x_mean) / self.x_std)
        return y * self.y_std + self.y_mean
