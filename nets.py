"""TD3's networks with the chain rule written out, and Adam on a flat parameter vector.

Why by hand: at TD3's sizes an update is about a dozen 256x256x256 matmuls, and autograd plus torch.optim add
bookkeeping of the same order (`run_experiments.py --bench`; docs/performance.md). A network is a stack of G
identical-shaped MLPs (G = 1: the actor; G = 2: the twin critics) whose parameters are views into one flat tensor,
so Adam and the soft update are a few vector operations. The tests check every gradient against autograd, and TD3
iterations against experiments/reference_td3.py. backward() takes the forward's output as a receipt: if another
forward ran in between (replacing the activations it reads), it raises instead of returning wrong gradients.

Shapes: x (G, B, in) or (B, in) shared by the G networks; weights W_l (G, in, out), biases b_l (G, 1, out); layer l
computes z_l = x_l W_l + b_l, and x_{l+1} = relu(z_l) except after the last layer, which is returned as is.
"""
from __future__ import annotations

import math

import torch

# relu'(z) g as one kernel: g where the layer's output is > 0 (the same as z > 0), else 0
# (g * (x > 0) would materialise a boolean mask and promote it).
_relu_backward = torch.ops.aten.threshold_backward


class StackedMLP:
    """G fully connected ReLU networks of the same sizes, evaluated together."""

    def __init__(self, sizes: list, stack: int, generator: torch.Generator, bf16_hidden: bool = False):
        self.sizes, self.stack, self.bf16_hidden = list(sizes), stack, bf16_hidden
        shapes = [s for i, o in zip(sizes[:-1], sizes[1:]) for s in ((stack, i, o), (stack, 1, o))]
        self.flat = torch.empty(sum(math.prod(s) for s in shapes))
        self.grad = torch.zeros_like(self.flat)      # d loss / d flat, written by backward()
        self.weights, self.biases = self._views(self.flat, shapes)
        self.grad_weights, self.grad_biases = self._views(self.grad, shapes)
        # nn.Linear's default initialisation, U(-1/sqrt(fan_in), 1/sqrt(fan_in)), each net independently.
        for w, b in zip(self.weights, self.biases):
            bound = 1.0 / math.sqrt(w.shape[1])
            for p in (w, b):
                p.copy_(torch.rand(p.shape, generator=generator) * (2 * bound) - bound)
        self._inputs = [None] * len(self.weights)   # x_l of the last forward pass, for backward()
        self._output = None                          # what the last forward pass returned: backward's receipt

    @staticmethod
    def _views(flat: torch.Tensor, shapes: list) -> tuple:
        views, at = [], 0
        for s in shapes:
            views.append(flat[at:at + math.prod(s)].view(s))
            at += math.prod(s)
        return views[0::2], views[1::2]

    def parameters(self) -> list:
        return self.weights + self.biases

    def forward(self, x: torch.Tensor, nets: int | None = None) -> torch.Tensor:
        """Output of the first `nets` networks (default all), shape (nets, B, out)."""
        nets = self.stack if nets is None else nets
        if x.dim() == 2:
            x = x.expand(nets, -1, -1)
        last = len(self.weights) - 1
        for l, (w, b) in enumerate(zip(self.weights, self.biases)):
            self._inputs[l] = x
            if self._low(l):                           # bfloat16 operands and product (fp32 accumulation), back to fp32
                x = torch.bmm(x.bfloat16(), w[:nets].bfloat16()).float().add_(b[:nets])
            else:                                      # bmm + in-place bias rather than baddbmm: measured faster
                x = torch.bmm(x, w[:nets]).add_(b[:nets])
            if l < last:
                x.relu_()
        self._output = x
        return x

    __call__ = forward

    def _low(self, l: int) -> bool:
        """Is layer l computed in bfloat16?  Only the hidden-to-hidden layers, and only when asked."""
        return self.bf16_hidden and 0 < l < len(self.weights) - 1

    def backward(self, output: torch.Tensor, grad_out: torch.Tensor, param_grads: bool = True,
                 input_grad: bool = False):
        """Back-propagate d loss / d output (nets, B, out) through the forward pass that returned
        `output` (or a view of it); raises if another forward of this network ran since.

        Writes d loss / d parameters into `grad` when `param_grads` (networks not in that forward pass get no
        gradient written); returns d loss / d input (nets, B, in) when `input_grad`, else None.
        """
        kept = self._output
        if kept is None or (output is not kept and output._base is not kept):
            raise RuntimeError(f"{type(self).__name__}.backward: `output` is not what this network's last "
                               "forward pass returned (another forward of the same network ran in between and "
                               "replaced the activations backward needs, or none ran): call backward before "
                               "the network's next forward")
        g = grad_out
        nets = g.shape[0]
        for l in reversed(range(len(self.weights))):
            x = self._inputs[l]
            low = self._low(l)
            if param_grads:
                if low:
                    self.grad_weights[l][:nets] = torch.bmm(x.bfloat16().transpose(1, 2), g.bfloat16())
                else:
                    torch.bmm(x.transpose(1, 2), g, out=self.grad_weights[l][:nets])   # dL/dW = x^T g
                torch.sum(g, dim=1, keepdim=True, out=self.grad_biases[l][:nets])  # dL/db = sum_B g
            if l == 0 and not input_grad:
                return None
            if low:
                g = torch.bmm(g.bfloat16(), self.weights[l][:nets].bfloat16().transpose(1, 2)).float()
            elif g.shape[2] == 1:                                   # one output: an outer product, not a matmul
                g = g * self.weights[l][:nets].transpose(1, 2)
            else:
                g = torch.bmm(g, self.weights[l][:nets].transpose(1, 2))               # dL/dx = g W^T
            if l > 0:
                g = _relu_backward(g, x, 0)                                         # through the ReLU
        return g

    def copy(self) -> "StackedMLP":
        """An independent copy (the target networks): own parameters, own gradient and buffers."""
        new = object.__new__(type(self))
        new.__dict__.update(self.__dict__)
        shapes = [tuple(p.shape) for pair in zip(self.weights, self.biases) for p in pair]
        new.flat, new.grad = self.flat.clone(), torch.zeros_like(self.grad)
        new.weights, new.biases = self._views(new.flat, shapes)
        new.grad_weights, new.grad_biases = self._views(new.grad, shapes)
        new._inputs, new._output = [None] * len(self.weights), None
        return new

    def state_dict(self) -> dict:
        return {"sizes": list(self.sizes), "stack": self.stack, "flat": self.flat.clone()}

    def load_state_dict(self, d: dict) -> None:
        if list(d["sizes"]) != self.sizes or d["stack"] != self.stack:
            raise ValueError(f"network of sizes {d['sizes']} x{d['stack']} cannot be loaded into "
                             f"one of sizes {self.sizes} x{self.stack}")
        self.flat.copy_(d["flat"])


class Adam:
    """Adam (Kingma & Ba, 2015) on one flat parameter vector, torch.optim.Adam's arithmetic
    (bias-corrected moments, eps outside the square root): five vector operations per step.

    As fast as torch.optim.Adam(fused=True) on the same flat vector, and unlike it does not
    import torch._dynamo (a slow import, once per process) on construction."""

    def __init__(self, param: torch.Tensor, grad: torch.Tensor, lr: float,
                 betas: tuple = (0.9, 0.999), eps: float = 1e-8):
        self.param, self.grad, self.lr, self.betas, self.eps = param, grad, lr, betas, eps
        self.m, self.v, self.t = torch.zeros_like(param), torch.zeros_like(param), 0
        self._denom = torch.empty_like(param)        # preallocated: no large temporary per step

    def step(self) -> None:
        b1, b2 = self.betas
        self.t += 1
        self.m.lerp_(self.grad, 1 - b1)                                # m = b1 m + (1 - b1) g
        self.v.mul_(b2).addcmul_(self.grad, self.grad, value=1 - b2)   # v = b2 v + (1 - b2) g^2
        denom = torch.sqrt(self.v, out=self._denom).div_(math.sqrt(1 - b2 ** self.t)).add_(self.eps)
        self.param.addcdiv_(self.m, denom, value=-self.lr / (1 - b1 ** self.t))     # -lr m_hat / (sqrt(v_hat) + eps)

    def state_dict(self) -> dict:
        return {"m": self.m.clone(), "v": self.v.clone(), "t": self.t}

    def load_state_dict(self, d: dict) -> None:
        self.m.copy_(d["m"])
        self.v.copy_(d["v"])
        self.t = d["t"]
