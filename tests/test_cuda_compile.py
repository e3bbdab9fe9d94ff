"""Every kernel module compiles to CUDA (sm_90), also on machines without a GPU, so CUDA-only
compile errors are caught where CI runs."""

import importlib
import pkgutil

import pytest
import warp as wp

import warpgs.kernels

MODULES = sorted(m.name for m in pkgutil.iter_modules(warpgs.kernels.__path__))


@pytest.mark.parametrize("name", MODULES)
def test_kernel_module_compiles_for_cuda(name, tmp_path):
    module = importlib.import_module(f"warpgs.kernels.{name}")
    files = wp.compile_aot_module(module, arch=90, module_dir=tmp_path)
    assert any(str(f).endswith((".cubin", ".ptx")) for f in files), files
