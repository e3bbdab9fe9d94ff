import os

import pytest

os.environ.setdefault("PYVISTA_OFF_SCREEN", "true")


def _devices():
    import warp as wp

    from warpgs.device import init_warp

    init_warp()
    return ["cpu"] + (["cuda:0"] if wp.is_cuda_available() else [])


DEVICES = _devices()


@pytest.fixture(params=DEVICES)
def device(request):
    """Every kernel test runs once per available Warp device: "cpu" always, "cuda:0" where present."""
    return request.param
