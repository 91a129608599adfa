"""The package: `import peeropt` and the integrator work without mujoco or matplotlib."""

from __future__ import annotations

import subprocess
import sys
import textwrap

SCRIPT = textwrap.dedent(
    """
    import sys

    class Block:
        def find_spec(self, name, path=None, target=None):
            if name.split(".")[0] in ("mujoco", "matplotlib"):
                raise ModuleNotFoundError(f"No module named {name!r} (blocked)", name=name)
            return None

    sys.meta_path.insert(0, Block())
    import numpy as np
    import peeropt as po
    from peeropt._synthetic import plane_recording

    rec, _ = plane_recording(width=32, height=24, samples=3)
    out = po.integrate(rec, po.Plane.at_distance(4.0))
    assert out.image.shape == (24, 32, 1) and float(out.weight.max()) == 3.0
    m = po.horizontal_shift(0.2, 5)
    assert np.asarray(m.offsets).shape == (5, 2)
    assert not any(k.split(".")[0] in ("mujoco", "matplotlib") for k in sys.modules)
    print("OK")
    """
)


def test_import_and_integrate_without_mujoco_or_matplotlib():
    proc = subprocess.run([sys.executable, "-c", SCRIPT], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert proc.stdout.strip().endswith("OK")
