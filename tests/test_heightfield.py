"""The height-field focal surface (a digital elevation model) and its loader: ray hits against analytic answers
and dense sampling, grazing rays, derivatives against finite differences, integrals against a world plane, the
GeoTIFF and PNG + JSON readers and their errors, the command line and the autofocus parameterisation.

Every field here has the same (21, 25) grid and every ray batch 64 rays, so one compilation serves them all."""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import peeropt as po
from peeropt._integrate.api import choose_method
from peeropt._scenes.synthetic import plane_recording, random_texture

SPACING = 0.25
XS = np.arange(-3.0, 3.0 + 1e-9, SPACING)  # 25 columns along x
YS = np.arange(-2.5, 2.5 + 1e-9, SPACING)  # 21 rows along y
N_RAYS = 64
DISTANCE = 4.0  # plane_recording's target: the world plane Z = 4 (world = the centre camera's frame)
APERTURE = 1.0  # m: 51 px of disparity per 1 / m of inverse distance in the 48-pixel-wide views


def _field(fn, *, origin=(XS[0], YS[0]), offset=0.0) -> po.HeightField:
    X, Y = np.meshgrid(XS - XS[0] + origin[0], YS - YS[0] + origin[1])
    return po.HeightField.create(fn(X, Y), origin, SPACING, offset=offset)


def _bumps(X, Y):
    return DISTANCE + 0.3 * np.sin(1.7 * X + 0.4) * np.cos(1.3 * Y) + 0.15 * np.cos(2.9 * X - 2.1 * Y)


@jax.jit
def _hit(field, o, d):
    return field.intersect(o, d)


def _rays(seed: int, spread: float) -> jnp.ndarray:
    rng = np.random.default_rng(seed)
    d = np.concatenate([rng.uniform(-spread, spread, (N_RAYS, 2)), np.ones((N_RAYS, 1))], 1)
    return jnp.asarray(d, jnp.float32)


def test_flat_and_tilted_fields_are_met_where_their_planes_are():
    o = jnp.array([0.1, -0.2, 0.0])
    d = _rays(0, 0.9)  # some rays leave the footprint (|x| <= 3, |y| <= 2.5) before the surface
    for a, b in [(0.0, 0.0), (0.2, -0.1)]:
        t, hit = _hit(_field(lambda X, Y: DISTANCE + a * X + b * Y), o, d)
        tp, front = po.Plane(jnp.array([-a, -b, 1.0]), jnp.asarray(DISTANCE), frame="world").intersect(o, d)
        p = np.asarray(o[None, :] + d * tp[:, None])
        inside = np.asarray(front) & (np.abs(p[:, 0]) < 3.0) & (np.abs(p[:, 1]) < 2.5)
        assert np.array_equal(np.asarray(hit), inside) and 0 < inside.sum() < N_RAYS
        np.testing.assert_allclose(np.asarray(t)[inside], np.asarray(tp)[inside], atol=1e-4)
        assert np.all(np.asarray(t)[~inside] == 0)


def test_bumpy_field_is_met_at_the_first_crossing_on_the_surface():
    field = _field(_bumps)
    # A camera at an angle: rays cross several bumps' worth of grid before they meet the surface.
    o = jnp.array([-2.0, 1.5, 1.0])
    d = _rays(1, 0.4) + jnp.array([[0.35, -0.25, 0.0]])
    t, hit = _hit(field, o, d)
    assert hit.sum() >= N_RAYS - 4
    p = o[None, :] + d * t[:, None]
    z = field.height(p[:, 0], p[:, 1])
    assert float(jnp.max(jnp.where(hit, jnp.abs(p[:, 2] - z), 0.0))) < 1e-4
    # No earlier crossing: the ray stays on the camera's side of the surface up to the hit (numpy bilinear).
    s = np.linspace(0.0, 1.0 - 1e-4, 400)[None, :] * np.asarray(t)[:, None]
    q = np.asarray(o)[None, None, :] + np.asarray(d)[:, None, :] * s[..., None]
    gap = q[..., 2] - _bilinear(np.asarray(field.heights), q[..., 0], q[..., 1])
    assert np.all(np.where(np.asarray(hit)[:, None], gap < 1e-5, True))


def _bilinear(h, x, y):
    c, r = (x - XS[0]) / SPACING, (y - YS[0]) / SPACING
    c0, r0 = np.clip(np.floor(c), 0, h.shape[1] - 2).astype(int), np.clip(np.floor(r), 0, h.shape[0] - 2).astype(int)
    a, b = c - c0, r - r0
    return ((h[r0, c0] * (1 - a) + h[r0, c0 + 1] * a) * (1 - b) + (h[r0 + 1, c0] * (1 - a) + h[r0 + 1, c0 + 1] * a) * b)


def test_grazing_rays_hit_far_or_miss_and_keep_finite_derivatives():
    field = _field(lambda X, Y: np.full_like(X, DISTANCE))
    o = jnp.array([-2.9, 0.0, DISTANCE - 0.1])  # 10 cm above a flat field, looking along it
    slopes = np.concatenate([np.linspace(0.01, 0.1, N_RAYS - 2), [0.0, -0.05]])
    d = jnp.asarray(np.stack([np.ones(N_RAYS), np.zeros(N_RAYS), slopes], 1), jnp.float32)
    t, hit = _hit(field, o, d)
    expect = np.where(slopes > 0, 0.1 / np.where(slopes > 0, slopes, 1.0), 0.0)
    ok = (slopes > 0) & (expect < 5.9)  # the footprint ends at x = 3
    assert np.array_equal(np.asarray(hit), ok)
    np.testing.assert_allclose(np.asarray(t)[ok], expect[ok], rtol=1e-4)
    g = jax.grad(lambda off: jnp.sum(_hit(field.with_offset(off), o, d)[0]))(0.0)
    assert np.isfinite(float(g)) and float(g) > 0  # lowering the field (z grows away) moves hits farther


def test_gradients_in_offset_and_heights_match_finite_differences():
    field = _field(_bumps)
    o = jnp.array([0.1, -0.2, 0.0])
    d = _rays(2, 0.3)
    hit = _hit(field, o, d)[1]

    def f(off, heights):
        hf = po.HeightField(heights, field.origin, field.spacing, off)
        return jnp.sum(jnp.where(hit, _hit(hf, o, d)[0], 0.0))

    g_off, g_h = jax.grad(f, argnums=(0, 1))(jnp.float32(0.0), field.heights)
    eps = 1e-2
    fd_off = (f(jnp.float32(eps), field.heights) - f(jnp.float32(-eps), field.heights)) / (2 * eps)
    assert np.isfinite(float(g_off)) and float(g_off) == pytest.approx(float(fd_off), rel=2e-2)
    v = jnp.asarray(np.random.default_rng(3).normal(size=field.heights.shape), jnp.float32)
    fd_h = (f(jnp.float32(0.0), field.heights + eps * v) - f(jnp.float32(0.0), field.heights - eps * v)) / (2 * eps)
    assert float(jnp.sum(g_h * v)) == pytest.approx(float(fd_h), rel=3e-2)


@pytest.fixture(scope="module")
def small_recording():
    rec, _ = plane_recording(width=48, height=32, samples=5, aperture=APERTURE, distance=DISTANCE,
                             texture=random_texture(0, cell=0.05))
    return rec


def test_flat_field_integrates_like_the_world_plane_on_the_general_surface_path(small_recording):
    rec = small_recording
    flat = _field(lambda X, Y: np.full_like(X, DISTANCE - 1.0), offset=1.0)
    view = po.default_view(rec)
    assert choose_method(rec, flat, view) in ("cpu", "points")
    with pytest.raises(po.SurfaceError, match="needs a Plane"):
        po.integrate(rec, flat, method="plane")
    ref = po.integrate(rec, po.Plane.world_z(DISTANCE))
    out = po.integrate(rec, flat)
    np.testing.assert_allclose(np.asarray(out.image), np.asarray(ref.image), atol=2e-4)
    np.testing.assert_array_equal(np.asarray(out.weight), np.asarray(ref.weight))
    # The same grid moved to x <= 0.5: the view's pixels beyond it see nothing (weight 0, value 0).
    half = _field(lambda X, Y: np.full_like(X, DISTANCE), origin=(-5.5, YS[0]))
    part = po.integrate(rec, half)
    x_hit = np.broadcast_to((np.arange(48) - float(view.intrinsics.cx)) / float(view.intrinsics.fx) * DISTANCE,
                            (32, 48))
    w = np.asarray(part.weight)
    assert np.all(w[x_hit > 0.51] == 0) and np.all(np.asarray(part.image)[x_hit > 0.51] == 0)
    np.testing.assert_array_equal(w[x_hit < 0.49], np.asarray(ref.weight)[x_hit < 0.49])


def test_height_field_description_round_trips_and_bad_fields_are_refused():
    field = _field(_bumps, offset=0.5)
    back = po.surface_from_dict(json.loads(json.dumps(field.to_dict())))
    assert isinstance(back, po.HeightField) and back.frame == "world"
    for name in ("heights", "origin", "spacing", "offset"):
        np.testing.assert_allclose(np.asarray(getattr(back, name)), np.asarray(getattr(field, name)), atol=1e-6)
    with pytest.raises(po.SurfaceError, match="world frame"):
        po.HeightField(field.heights, field.origin, field.spacing, field.offset, frame="view")
    bad = np.asarray(field.heights).copy()
    bad[3, 4] = np.nan
    with pytest.raises(po.SurfaceError, match="row 3, column 4"):
        po.HeightField.create(bad, (0.0, 0.0), 1.0).validate()
    with pytest.raises(po.SurfaceError, match="spacing"):
        po.HeightField.create(field.heights, (0.0, 0.0), (1.0, 0.0)).validate()


# ------------------------------------------------------------------------------------------- DEM files


def _geotiff(path, heights, *, scale=(0.5, 0.5), tie=(0.0, 0.0, 0.0, 100.0, 200.0, 0.0), point=False,
             nodata=None):
    tifffile = pytest.importorskip("tifffile")
    tags = [(33550, "d", 3, (*scale, 0.0)), (33922, "d", 6, tie)]
    if point:
        tags.append((34735, "H", 8, (1, 1, 0, 1, 1025, 0, 1, 2)))
    if nodata is not None:
        tags.append((42113, "s", 0, f"{nodata}\x00"))
    tifffile.imwrite(path, np.asarray(heights, np.float32), extratags=tags)


def test_geotiff_round_trip_reads_the_geo_tags(tmp_path):
    h = np.random.default_rng(4).uniform(-2, 3, size=(5, 7)).astype(np.float32)
    _geotiff(tmp_path / "area.tif", h)
    f = po.load_dem(tmp_path / "area.tif", offset=1.5)
    np.testing.assert_array_equal(np.asarray(f.heights), h)
    # PixelIsArea: the tie point (100, 200) is the corner of pixel (0, 0); rows run south (y falls by 0.5).
    np.testing.assert_allclose(np.asarray(f.origin), [100.25, 199.75])
    np.testing.assert_allclose(np.asarray(f.spacing), [0.5, -0.5])
    assert float(f.offset) == 1.5
    _geotiff(tmp_path / "point.tif", h, point=True, tie=(2.0, 1.0, 0.0, 10.0, 20.0, 0.0))
    g = po.load_dem(tmp_path / "point.tif", negate=True)
    np.testing.assert_allclose(np.asarray(g.origin), [10.0 - 2 * 0.5, 20.0 + 1 * 0.5])
    np.testing.assert_array_equal(np.asarray(g.heights), -h)
    # The grid point (row 2, column 3) of the file is where the field has that height.
    x, y = 10.0 + (3 - 2) * 0.5, 20.0 - (2 - 1) * 0.5
    assert float(g.height(jnp.float32(x), jnp.float32(y))) == pytest.approx(-float(h[2, 3]), abs=1e-5)


def test_png_with_sidecar_round_trip(tmp_path):
    v = np.random.default_rng(5).integers(0, 65536, size=(6, 9)).astype(np.uint16)
    po.write_image(tmp_path / "dem.png", v)
    meta = {"origin_x": -1.0, "origin_y": 2.0, "pixel_size": 0.25, "height_min": -3.0, "height_max": 5.0}
    (tmp_path / "dem.json").write_text(json.dumps(meta))
    f = po.load_dem(tmp_path / "dem.png")
    np.testing.assert_allclose(np.asarray(f.heights), -3.0 + 8.0 * v / 65535.0, atol=1e-5)
    np.testing.assert_allclose(np.asarray(f.origin), [-1.0, 2.0])
    np.testing.assert_allclose(np.asarray(f.spacing), [0.25, 0.25])


def test_bad_dem_files_raise_errors_naming_the_file_and_problem(tmp_path):
    with pytest.raises(po.DemError, match="not found"):
        po.load_dem(tmp_path / "none.tif")
    (tmp_path / "dem.asc").write_text("1 2\n3 4\n")
    with pytest.raises(po.DemError, match="GeoTIFF"):
        po.load_dem(tmp_path / "dem.asc")
    tifffile = pytest.importorskip("tifffile")
    tifffile.imwrite(tmp_path / "plain.tif", np.zeros((4, 4), np.float32))
    with pytest.raises(po.DemError, match="plain.tif: not a GeoTIFF: no ModelPixelScaleTag"):
        po.load_dem(tmp_path / "plain.tif")
    h = np.ones((4, 5), np.float32)
    h[1, 2] = -9999.0
    _geotiff(tmp_path / "nodata.tif", h, nodata=-9999)
    with pytest.raises(po.DemError, match=r"1 of 20 heights are missing .* row 1, column 2"):
        po.load_dem(tmp_path / "nodata.tif")
    _geotiff(tmp_path / "flat.tif", np.ones((4, 5)), scale=(0.0, 0.5))
    with pytest.raises(po.DemError, match="pixel size"):
        po.load_dem(tmp_path / "flat.tif")
    _geotiff(tmp_path / "line.tif", np.ones((1, 5)))
    with pytest.raises(po.DemError, match="2 x 2"):
        po.load_dem(tmp_path / "line.tif")
    po.write_image(tmp_path / "d.png", np.zeros((4, 4), np.uint8))
    with pytest.raises(po.DemError, match="sidecar"):
        po.load_dem(tmp_path / "d.png")
    meta = {"origin_x": 0, "origin_y": 0, "pixel_size": 1.0, "height_min": 0, "height_max": 1}
    for change, match in [({"pixel_size": 0.0}, "pixel_size must be positive"),
                          ({"height_max": None}, "height_max must be a finite number"),
                          ({"origin": 1}, "unknown key"), ({"origin_x": "drop"}, "origin_x must be")]:
        m = {k: v for k, v in {**meta, **change}.items() if not (k == "origin_x" and "origin" in change)}
        (tmp_path / "d.json").write_text(json.dumps(m))
        with pytest.raises(po.DemError, match=match):
            po.load_dem(tmp_path / "d.png")


# ------------------------------------------------------------------------------------ command line, autofocus


def test_cli_integrate_and_focal_stack_on_a_dem(small_recording, tmp_path):
    from peeropt._cli.main import main

    rec_dir = tmp_path / "rec"
    po.save_recording(small_recording, rec_dir)
    # The flat DEM of the other tests as a 16-bit PNG: heights 0..8 m, every value DISTANCE - 1 m.
    po.write_image(tmp_path / "dem.png", np.full((len(YS), len(XS)), round((DISTANCE - 1) / 8 * 65535), np.uint16))
    meta = {"origin_x": XS[0], "origin_y": YS[0], "pixel_size": SPACING, "height_min": 0.0, "height_max": 8.0}
    (tmp_path / "dem.json").write_text(json.dumps(meta))
    out = tmp_path / "dem.npy"
    argv = ["integrate", str(rec_dir), "--dem", str(tmp_path / "dem.png"), "--dem-offset", "1", "--out", str(out)]
    assert main(argv) == 0
    ref = np.asarray(po.integrate(small_recording, po.Plane.world_z(DISTANCE)).image)
    # The PNG's heights are 3.00005 m, not 3: the border rows' samples fall a rounding error outside the images.
    np.testing.assert_allclose(np.load(out)[1:-1, 1:-1], ref[1:-1, 1:-1], atol=2e-3)
    stack = tmp_path / "stack"
    argv = ["focal-stack", str(rec_dir), "--dem", str(tmp_path / "dem.png"), "--offsets", "0,1", "--format", "npy",
            "--out", str(stack)]
    assert main(argv) == 0
    doc = json.loads((stack / "stack.json").read_text())
    assert [layer["offset_m"] for layer in doc["layers"]] == [0.0, 1.0]
    np.testing.assert_allclose(np.load(stack / doc["layers"][1]["file"])[1:-1, 1:-1], ref[1:-1, 1:-1], atol=2e-3)
    assert main(["focal-stack", str(rec_dir), "--dem", str(tmp_path / "dem.png"), "--near", "1", "--far", "2",
                 "--layers", "2", "--out", str(tmp_path / "s2")]) == 2


def test_autofocus_dem_kind_moves_the_field_along_the_view_and_needs_its_option():
    """The "dem" parameterisation (an end-to-end fit compiles a Nelder-Mead over the march, about 30 s: the
    `peeropt autofocus --surface dem` command is checked for its options only)."""
    from peeropt._autofocus.parameters import build_surface, dem_aux
    from peeropt._cli.main import main

    field = _field(_bumps)
    # A camera at z = -26 looking down a tilted axis: world z grows by g = 0.8 per metre along the view ray.
    aux0 = {"ray": jnp.array([0.0, 0.0, 1.0]), "g": jnp.float32(0.8), "cz": jnp.float32(-26.0)}
    aux = {**aux0, **dem_aux("dem", field, aux0), "r0": jnp.float32(1.0), "max_tilt": jnp.float32(1.0)}
    assert dem_aux("plane", field, aux0) == {}
    bracket = jnp.array([1 / 40, 1 / 20])
    moved = build_surface("dem", jnp.array([0.0]), bracket, aux)  # t = 0: the bracket's middle, u = 0.0375
    level = float(np.median(np.asarray(field.heights)))
    assert isinstance(moved, po.HeightField)
    assert float(moved.offset) == pytest.approx(-26.0 + 0.8 / 0.0375 - level, rel=1e-5)
    with pytest.raises(po.SurfaceError, match="parallel"):
        dem_aux("dem", field, {**aux0, "g": jnp.float32(0.0)})
    with pytest.raises(po.AutofocusError, match="needs the option dem"):
        po.AutofocusOptions(dem=field).check_for("plane")
    with pytest.raises(po.AutofocusError, match="needs the option dem"):
        po.AutofocusOptions().check_for("dem")
    assert main(["autofocus", "rec", "--surface", "dem", "--json", "out.json"]) == 2  # before reading anything
