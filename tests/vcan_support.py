"""What the tests on a real vcan0 share (tests/test_vcan.py, tests/test_firmware_c.py): the VM tool, the
skip when no vcan0 can be had, the numeric pins that make runs on two CPUs bit-identical, and the guest
run's files."""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

_spec = importlib.util.spec_from_file_location("vcan_vm", ROOT / "scripts" / "vcan_vm.py")
vcan_vm = sys.modules.setdefault("vcan_vm", importlib.util.module_from_spec(_spec))
if not hasattr(vcan_vm, "run"):
    _spec.loader.exec_module(vcan_vm)


def vcan_vm_or_skip() -> None:
    """Skip (with the reason) unless the host has vcan or the VM's kernel and initramfs can be had (installing
    and fetching them where possible)."""
    if vcan_vm.host_vcan()[0]:
        return
    try:
        vcan_vm.ensure_image()
    except vcan_vm.VmError as exc:
        pytest.skip(f"no real vcan0 here: host kernel has no vcan, and no VM: {exc}")


def numeric_pins() -> dict[str, str]:
    """Environment that makes numpy and OpenBLAS pick the same floating-point kernels on any x86-64 CPU.

    Lock-step is deterministic on one machine, but not across CPUs: OpenBLAS (DYNAMIC_ARCH) and numpy's
    SIMD dispatch choose kernels by CPU, and their roundings differ in the last digits (measured: the
    VM's emulated CPU has no AVX-512, the host has; after 0.2 s the plant's E differs in the 16th digit
    without these pins, and is bit-identical with them).  So the reference run on the host and the run
    in the VM both run with: OpenBLAS's portable Prescott kernels, numpy's baseline code paths."""
    try:
        from numpy._core import _multiarray_umath as umath
    except ImportError:  # numpy < 2
        from numpy.core import _multiarray_umath as umath
    return {"OPENBLAS_CORETYPE": "Prescott", "NPY_DISABLE_CPU_FEATURES": " ".join(umath.__cpu_dispatch__)}


class Guest:
    """The guest run's files (in ``work``), how it ran (``result``) and the host's reference run (``ref``)."""

    def __init__(self, work: Path, ref: Path, result=None):
        self.work, self.ref, self.result = work, ref, result

    def text(self, name: str) -> str:
        return (self.work / name).read_text()

    def rc(self, name: str) -> int:
        return int(self.text(f"{name}.rc").split()[0])

    def json(self, name: str) -> dict:
        return json.loads(self.text(name))

    def err(self, name: str) -> str:
        p = self.work / f"{name}.err"
        return p.read_text()[-3000:] if p.exists() else ""
