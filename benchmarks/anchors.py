"""The real anchor libraries of the kernel benchmarks (spconv 2.3.8, nerfacc 0.5.3), where they are installed.

None of them is a dependency of nsmae. ``make bench-anchors`` builds ``.venv-anchors/`` (torch 2.13.0 CPU,
spconv 2.3.8, nerfacc 0.5.3, numpy) and runs every kernel benchmark with it and ``PYTHONPATH=plugin``; without
them a benchmark prints one line per skipped row (:func:`skip_line`) and still runs its other rows.

spconv 2.3.8's CPU path (its CPU-only wheel on a CPU-only torch) needs two fixes to run forward + backward
correctly; :func:`patch_spconv_cpu` applies them at run time to the imported ``spconv.pytorch.ops`` (nothing on
disk is changed):

1. The CUDA stream call in the backward: ``ops.indice_conv_backward`` (the backward of every ``SubMConv3d`` /
   ``SparseConv3d``) calls ``get_current_stream()``, i.e. ``torch.cuda.current_stream()``, unconditionally
   before it takes its CPU branch ("gather - GEMM - scatter-add"), so every backward raises ``AssertionError:
   Torch not compiled with CUDA enabled``. The forward guards the same call with ``if features.is_cuda``. Fix:
   ``ops.get_current_stream`` returns stream 0 when torch has no CUDA (the CPU branch never uses it).
2. The racy OpenMP scatter-add: ``SpconvOps.scatter_add_cpu`` (``GatherCPU::scatter_add``,
   ``spconv/csrc/sparse/gather.py``), used by the forward and the backward of every conv on the CPU, declares
   its row pointers ``buf`` and ``out_ptr`` outside the OpenMP-parallel ``tv::kernel_1d`` lambda and captures
   them by reference, so all threads share them: with more than one OpenMP thread a thread adds its row into
   the row another thread just pointed ``out_ptr`` at. Measured here: the input gradient of one 32-channel
   ``SubMConv3d`` on 60k voxels was off by up to 0.3 (of values ~10), different on every run, at 2 threads, and
   exact at 1. Fix: ``ops.SpconvOps`` is wrapped so that ``scatter_add_cpu`` is ``torch.Tensor.index_add_`` on
   views of the same buffers (the rows of one kernel offset are distinct, so the result is the same sum, in
   torch's threads); spconv's index-pair generation, gather and GEMMs are untouched.

spconv also bundles its own OpenMP runtime (``spconv.libs/libgomp-*.so``), which ``torch.set_num_threads`` does
not reach; :func:`spconv_omp_threads` sets it.

Not a benchmark itself (the name does not match ``bench_*.py``, so ``make bench`` skips it).
"""

from __future__ import annotations

import contextlib
import copy
import importlib
import os
import statistics
import time
from collections.abc import Callable

import torch
from _common import cpu_name, sync
from torch import nn

INSTALL_HINT = "make bench-anchors"
SPCONV_FIXES: list[str] = []


def try_import(name: str):
    """The module ``name``, or None when it is not installed (any import error: a broken build counts too)."""
    try:
        return importlib.import_module(name)
    except Exception:  # noqa: BLE001 - an anchor that does not import is an anchor that is not there
        return None


def skip_line(what: str, package: str) -> str:
    return f"{what}: skipped, {package} is not installed here (run `{INSTALL_HINT}` for the side-by-side row)"


def versions() -> str:
    out = []
    for name in ("spconv", "nerfacc"):
        mod = try_import(name)
        out.append(f"{name} {getattr(mod, '__version__', '?')}" if mod is not None else f"{name} not installed")
    return ", ".join(out)


def machine_line(device="cpu", anchors: bool = True) -> str:
    """One line: CPU (and GPU), cores, torch, threads, load average (and the anchor libraries' versions)."""
    device = torch.device(device)
    gpu = f" | device {device} {torch.cuda.get_device_name(device)}" if device.type == "cuda" else ""
    return (f"machine: {cpu_name()}, {os.cpu_count()} cores{gpu} | torch {torch.__version__} | "
            f"threads {torch.get_num_threads()} | load average "
            f"{', '.join(f'{v:.2f}' for v in os.getloadavg())}" + (f" | {versions()}" if anchors else ""))


def interleaved_times(fns: dict[str, Callable[[], object]], repeats: int, warmup: int = 1,
                      device="cpu") -> dict[str, list[float]]:
    """Seconds of every repeat of each function, the functions interleaved (and the order rotated every repeat)
    so that load from other processes hits all alike; ``warmup`` untimed rounds first."""
    names = list(fns)
    for _ in range(warmup):
        for name in names:
            fns[name]()
    times: dict[str, list[float]] = {name: [] for name in names}
    for rep in range(repeats):
        for name in names[rep % len(names):] + names[:rep % len(names)]:
            sync(device)
            t0 = time.perf_counter()
            fns[name]()
            sync(device)
            times[name].append(time.perf_counter() - t0)
    return times


def median(xs) -> float:
    return statistics.median(xs)


# ------------------------------------------------------------------------------------------------ spconv
def spconv_conv_from(layer: nn.Module) -> nn.Module:
    """The spconv 2.x conv equal to an nsmae ``SubMConv3d`` / ``SparseConv3d``, with its weight copied in.

    Both store the weight ``(out_channels, kz, ky, kx, in_channels)`` (spconv 2.x's KRSC layout, coordinates
    ``(b, z, y, x)`` in both), so the copy is one-to-one; spconv's submanifold conv is given the centred
    padding ``d (k - 1) / 2`` that nsmae's implies (mmdet3d passes the same).
    """
    spc = importlib.import_module("spconv.pytorch")
    from nsmae.ops.sparse import SparseConv3d, SubMConv3d

    common = dict(bias=layer.bias is not None, indice_key=layer.indice_key)
    if isinstance(layer, SubMConv3d):
        pad = tuple(d * (k - 1) // 2 for k, d in zip(layer.kernel_size, layer.dilation))
        new = spc.SubMConv3d(layer.in_channels, layer.out_channels, layer.kernel_size, stride=1, padding=pad,
                             dilation=layer.dilation, **common)
    elif isinstance(layer, SparseConv3d):
        new = spc.SparseConv3d(layer.in_channels, layer.out_channels, layer.kernel_size, stride=layer.stride,
                               padding=layer.padding, dilation=layer.dilation, **common)
    else:
        raise TypeError(f"no spconv counterpart for {type(layer).__name__}")
    new = new.to(device=layer.weight.device, dtype=layer.weight.dtype)
    if tuple(new.weight.shape) != tuple(layer.weight.shape):
        raise RuntimeError(f"spconv weight {tuple(new.weight.shape)} vs nsmae {tuple(layer.weight.shape)}")
    with torch.no_grad():
        new.weight.copy_(layer.weight)
        if layer.bias is not None:
            new.bias.copy_(layer.bias)
    return new


def _spconv_basic_block(block: nn.Module) -> nn.Module:
    """mmdet3d's ``SparseBasicBlock`` on spconv, ``relu(bn2(conv2(relu(bn1(conv1(x))))) + x)``, from nsmae's."""
    spc = importlib.import_module("spconv.pytorch")

    class SpconvBasicBlock(spc.SparseModule):  # a SparseModule: SparseSequential hands it the sparse tensor
        def __init__(self):
            super().__init__()
            self.conv1, self.bn1 = spconv_conv_from(block.conv1), copy.deepcopy(block.bn1)
            self.conv2, self.bn2 = spconv_conv_from(block.conv2), copy.deepcopy(block.bn2)
            self.act = copy.deepcopy(block.act)

        def forward(self, x):
            identity = x.features
            out = self.conv1(x)
            out = out.replace_feature(self.act(self.bn1(out.features)))
            out = self.conv2(out)
            return out.replace_feature(self.act(self.bn2(out.features) + identity))

    return SpconvBasicBlock()


def spconv_encoder_from(ours: nn.Module) -> nn.Module:
    """nsmae's :class:`~nsmae.models.lidar.SparseEncoder` rebuilt from spconv 2.x modules, weights and norms copied.

    ``SubMConv3d`` / ``SparseConv3d`` with the same indice keys (spconv shares the index pairs by key, as
    mmdet3d's encoder does), ``SparseSequential`` for the stages, the norms and activations applied to the
    features. Call it as ``net(features, coords, batch_size)``: the output is spconv's sparse tensor after
    ``conv_out`` (its ``.dense()`` reshaped is the BEV map).
    """
    spc = importlib.import_module("spconv.pytorch")
    from nsmae.models.lidar.sparse_encoder import SparseBasicBlock, SparseConvModule

    def module(m):
        if isinstance(m, SparseBasicBlock):
            return _spconv_basic_block(m)
        if isinstance(m, SparseConvModule):
            parts = []
            for step in m.order:
                parts.append(spconv_conv_from(m.conv) if step == "conv" else copy.deepcopy(getattr(m, step)))
            return spc.SparseSequential(*parts)
        if isinstance(m, nn.Sequential):
            return spc.SparseSequential(*(module(c) for c in m))
        raise TypeError(f"no spconv counterpart for {type(m).__name__}")

    net = _SpconvEncoder(ours.sparse_shape)
    net.conv_input = module(ours.conv_input)
    net.encoder_layers = module(ours.encoder_layers)
    net.conv_out = module(ours.conv_out)
    return net


class _SpconvEncoder(nn.Module):
    def __init__(self, sparse_shape):
        super().__init__()
        self.sparse_shape = list(sparse_shape)

    def forward(self, features, coords, batch_size):
        spc = importlib.import_module("spconv.pytorch")
        x = spc.SparseConvTensor(features, coords.int(), self.sparse_shape, batch_size)
        return self.conv_out(self.encoder_layers(self.conv_input(x)))


class _SpconvOpsFixed:
    """``spconv.pytorch.ops.SpconvOps`` with ``scatter_add_cpu`` done by ``torch.Tensor.index_add_`` (fix 2)."""

    def __init__(self, base):
        self._base = base

    def __getattr__(self, name):
        return getattr(self._base, name)

    @staticmethod
    def scatter_add_cpu(out, inp, inds) -> None:
        idx = torch.from_numpy(inds.numpy_view()).long()  # views of the tv tensors' (torch-owned) memory
        src = torch.from_numpy(inp.numpy_view())[: idx.numel()]
        torch.from_numpy(out.numpy_view()).index_add_(0, idx, src)


def patch_spconv_cpu(stream: bool = True, scatter: bool = True) -> list[str]:
    """Apply the CPU fixes of spconv 2.3.8 (module docstring) to the imported ``spconv.pytorch.ops``, once each.

    Returns the fixes applied so far (also in :data:`SPCONV_FIXES`).
    """
    ops = importlib.import_module("spconv.pytorch.ops")
    if stream and not any(f.startswith("1") for f in SPCONV_FIXES) and not torch.cuda.is_available():
        # indice_conv_backward calls get_current_stream() (torch.cuda.current_stream()) before it takes its CPU
        # branch, which raises on a CPU-only torch; the CPU branch never uses the stream.
        ops.get_current_stream = lambda: 0  # only the CUDA branches use the stream; the CPU branch ignores it
        SPCONV_FIXES.append("1: the CUDA stream call in the conv backward (ops.get_current_stream returns 0)")
    if scatter and not isinstance(ops.SpconvOps, _SpconvOpsFixed):
        # GatherCPU::scatter_add (spconv/csrc/sparse/gather.py) declares its row pointers `buf` / `out_ptr`
        # outside the OpenMP-parallel tv::kernel_1d lambda and captures them by reference: all threads share
        # them, so with more than one OpenMP thread rows are added into other threads' rows.
        ops.SpconvOps = _SpconvOpsFixed(ops.SpconvOps)
        SPCONV_FIXES.append("2: the racy OpenMP scatter-add (SpconvOps.scatter_add_cpu -> torch index_add_)")
    return SPCONV_FIXES


@contextlib.contextmanager
def spconv_own_scatter():
    """Inside the block spconv uses its own (racy beyond one OpenMP thread) scatter-add again: for timing spconv
    as shipped at one thread, where the race cannot happen."""
    ops = importlib.import_module("spconv.pytorch.ops")
    fixed = ops.SpconvOps
    if isinstance(fixed, _SpconvOpsFixed):
        ops.SpconvOps = fixed._base
    try:
        yield
    finally:
        ops.SpconvOps = fixed


def spconv_omp_threads(n: int) -> bool:
    """Set the OpenMP threads of spconv's own bundled libgomp (``spconv.libs/libgomp-*.so``), which
    ``torch.set_num_threads`` does not reach (its gather runs there). False when that library is not found."""
    import ctypes
    import glob
    import os

    spconv = importlib.import_module("spconv")
    libs = glob.glob(os.path.join(os.path.dirname(os.path.dirname(spconv.__file__)), "spconv.libs", "libgomp*.so*"))
    if not libs:
        return False
    ctypes.CDLL(libs[0]).omp_set_num_threads(int(n))
    return True


def copy_bandwidth(device="cpu", nbytes: int = 256 << 20, repeats: int = 7) -> float:
    """STREAM-like copy bandwidth: bytes read + written per second by ``Tensor.copy_`` of a ``nbytes`` float32
    buffer (best of ``repeats``, after one untimed copy that faults the pages in)."""
    src = torch.empty(nbytes // 4, device=device).uniform_()
    dst = torch.empty_like(src)
    dst.copy_(src)
    best = float("inf")
    for _ in range(repeats):
        sync(device)
        t0 = time.perf_counter()
        dst.copy_(src)
        sync(device)
        best = min(best, time.perf_counter() - t0)
    return 2 * nbytes / best
