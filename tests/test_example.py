"""examples/drop_bodies.py: spheres dropped onto the reconstructed room come to rest on its floor (z = 0),
checked by reading the written USD back with pxr."""

import importlib.util
from pathlib import Path

import numpy as np
from pxr import Usd, UsdGeom

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "drop_bodies.py"
RADIUS = 0.05
DROP_HEIGHT = 0.4
FPS = 60.0


def load_example():
    spec = importlib.util.spec_from_file_location("drop_bodies", EXAMPLE)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_spheres_come_to_rest_on_the_reconstructed_floor(tmp_path, device, capsys):
    example = load_example()
    code = example.main(["--device", device, "--frames", "5", "--width", "96", "--iterations", "10",
                         "--bodies", "3", "--radius", str(RADIUS), "--drop-height", str(DROP_HEIGHT),
                         "--seconds", "1.5", "--fps", str(FPS), "--engine", "warp", "--out", str(tmp_path)])
    assert code == 0
    assert "final height" in capsys.readouterr().out

    stage = Usd.Stage.Open(str(tmp_path / "bodies.usda"))
    assert UsdGeom.GetStageMetersPerUnit(stage) == 1.0 and UsdGeom.GetStageUpAxis(stage) == UsdGeom.Tokens.z
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath("/World/ReconstructedMesh"))
    assert len(mesh.GetFaceVertexIndicesAttr().Get()) > 0
    bodies = [UsdGeom.Sphere(p) for p in stage.GetPrimAtPath("/World/Bodies").GetChildren()]
    assert len(bodies) == 3
    end = stage.GetEndTimeCode()
    assert end == 1.5 * FPS
    for body in bodies:
        assert body.GetRadiusAttr().Get() == RADIUS
        xform = UsdGeom.Xformable(body)

        def centre(time):
            return np.array(xform.ComputeLocalToWorldTransform(Usd.TimeCode(time)).ExtractTranslation())

        start, before_end, final = centre(0), centre(end - 1), centre(end)
        assert abs(start[2] - DROP_HEIGHT) < 0.02  # released well above the floor ...
        assert abs(final[2] - RADIUS) < 0.01  # ... resting on the room's floor at z = 0, within 1 cm
        assert np.linalg.norm(final - before_end) * FPS < 0.01  # at rest: under 1 cm/s
        assert np.linalg.norm(final[:2] - start[:2]) < 0.05  # a vertical drop onto level floor
        assert -2.0 < final[0] < 2.0 and -1.5 < final[1] < 1.5  # inside the 4 x 3 m room
