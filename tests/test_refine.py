"""Pose refinement by focusing: a perturbed synthetic recording is recovered, the gauge holds, dof restricts the
corrections, bounds are reported, written poses round-trip through the loader (AOS JSON and manifest), and the
command line refuses existing outputs and bad options."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

import peeropt as po
from peeropt._cli.main import main
from peeropt._refine.corrections import rodrigues_np

DISTANCE = 2.0
LEVELS = (2, 1)


@pytest.fixture(scope="module")
def truth():
    rec, _ = po.plane_recording(width=64, height=48, samples=8, aperture=0.25, distance=DISTANCE,
                                texture=po.random_texture(3, cell=0.08))
    return rec


def _perturbed(rec, t_sigma=0.02, r_sigma_deg=0.2, seed=0, axes=3):
    """The recording with seeded pose noise (translation in m, rotation in degrees); the view image untouched."""
    rng = np.random.default_rng(seed)
    n = len(rec)
    dt = np.zeros((n, 3))
    dt[:, :axes] = rng.normal(0.0, t_sigma, (n, axes))
    dr = rng.normal(0.0, np.radians(r_sigma_deg), (n, 3))
    dt[n // 2] = 0.0
    dr[n // 2] = 0.0
    return dataclasses.replace(rec, rotation=rec.rotation @ rodrigues_np(dr), translation=rec.translation + dt)


def _rms(a, b):
    return float(np.sqrt(np.mean(np.sum((a.translation - b.translation) ** 2, axis=1))))


def _angles_deg(a, b):
    cos = (np.trace(np.swapaxes(a.rotation, 1, 2) @ b.rotation, axis1=1, axis2=2) - 1) / 2
    return np.degrees(np.arccos(np.clip(cos, -1, 1)))


def test_refinement_recovers_perturbed_poses_with_the_view_fixed(truth):
    noisy = _perturbed(truth)
    out, rep = po.refine_poses(noisy, po.Plane.at_distance(DISTANCE), options=po.RefinePosesOptions(levels=LEVELS))
    before, after = _rms(noisy, truth), _rms(out, truth)
    # A wrong sign of the objective or of a correction would make these worse, not better.
    assert after < 0.6 * before, (before, after)
    # On one plane a turn and a shift move the image alike (to 0.2 px here): the rotation is barely observable.
    assert _angles_deg(out, truth).mean() < _angles_deg(noisy, truth).mean()
    assert all(a < b for a, b in zip(rep.objective_after, rep.objective_before, strict=True))
    v = len(truth) // 2
    np.testing.assert_array_equal(out.rotation[v], noisy.rotation[v])
    np.testing.assert_array_equal(out.translation[v], noisy.translation[v])
    np.testing.assert_array_equal(out.images, noisy.images)
    assert rep.view == v and rep.levels == LEVELS and rep.at_bound == ()
    np.testing.assert_allclose(rep.translation_m, out.translation - noisy.translation, atol=1e-12)
    back = po.RefineReport.from_dict(json.loads(json.dumps(rep.to_dict())))
    assert back.to_dict() == rep.to_dict()
    # One entry of stage timings per level, its stages within the call's wall time (no depth sweep: 0 s).
    assert [t["factor"] for t in rep.timings] == [float(f) for f in LEVELS]
    for t in rep.timings:
        assert set(t) == {"factor", "level", "depth", "objective", "solve"} and t["depth"] < 0.05
        assert all(t[k] >= 0 for k in t) and t["solve"] > 0
    assert sum(t["level"] + t["depth"] + t["objective"] + t["solve"] for t in rep.timings) <= rep.seconds


def test_in_plane_dof_and_mean_gauge(truth):
    noisy = _perturbed(truth, r_sigma_deg=0.0, axes=2, seed=1)
    opts = po.RefinePosesOptions(levels=LEVELS, dof="in-plane", gauge="mean")
    out, rep = po.refine_poses(noisy, po.Plane.at_distance(DISTANCE), options=opts)
    assert np.all(rep.corrections[:, 2:] == 0.0)  # only tx, ty move
    np.testing.assert_allclose(rep.corrections.mean(axis=0), 0.0, atol=1e-9)
    np.testing.assert_allclose(out.rotation, noisy.rotation, atol=1e-12)
    assert rep.corrections[len(truth) // 2].any()  # the mean gauge moves the view image too
    # The mean gauge keeps the mean error: compare after removing each set's mean translation.
    err = lambda r: r.translation - truth.translation - (r.translation - truth.translation).mean(0)  # noqa: E731
    assert np.sqrt(np.mean(err(out) ** 2)) < 0.5 * np.sqrt(np.mean(err(noisy) ** 2))


def test_bounds_hold_and_are_reported(truth):
    noisy = _perturbed(truth, seed=2)
    opts = po.RefinePosesOptions(levels=LEVELS, dof="translation", max_translation=0.002)
    _, rep = po.refine_poses(noisy, po.Plane.at_distance(DISTANCE), options=opts)
    assert np.all(np.abs(rep.corrections[:, :3]) <= 0.002) and np.all(rep.corrections[:, 3:] == 0.0)
    assert len(rep.at_bound) >= len(truth) // 2
    assert len(truth) // 2 not in rep.at_bound


def test_grey_images_ignore_offset_and_scale_of_the_recording_and_match_exposures(truth):
    from peeropt._refine.objective import grey_images, matched_exposure

    img = np.asarray(truth.images, np.float32)
    base = grey_images(truth)
    # A thermal camera's counts on a large offset, in other units: the same contrast (dark level and mean).
    moved = dataclasses.replace(truth, images=28000.0 + 100.0 * img)
    np.testing.assert_allclose(grey_images(moved), base, rtol=0, atol=2e-3)
    # Per-image gains and offsets are undone: medians and spreads equal the recording's typical ones.
    rng = np.random.default_rng(0)
    g = img.mean(axis=-1)
    gain, off = rng.uniform(0.7, 1.4, len(truth)), rng.normal(0.0, 0.3, len(truth))
    back = matched_exposure(g * gain[:, None, None] + off[:, None, None])
    med = np.median(back.reshape(len(truth), -1), axis=1)
    mad = np.median(np.abs(back.reshape(len(truth), -1) - med[:, None]), axis=1)
    np.testing.assert_allclose(med, med[0], atol=1e-5)
    np.testing.assert_allclose(mad, mad[0], rtol=1e-4)
    # ... up to one map common to every image: the images agree again as the true ones do.
    ref = matched_exposure(g)
    a, b = np.polyfit(ref.ravel(), back.ravel(), 1)
    np.testing.assert_allclose(back, a * ref + b, atol=1e-4)
    # The gain is clamped: an image 10 x brighter in contrast is brought down by 2 only.
    ten = g.copy()
    ten[0] = 10.0 * g[0]
    flat = matched_exposure(ten).reshape(len(truth), -1)
    assert np.median(np.abs(flat[0] - np.median(flat[0]))) == pytest.approx(
        5.0 * np.median(np.abs(flat[1] - np.median(flat[1]))), rel=0.2)


def _box_reference(a, f):
    n, h, w = a.shape
    return a[:, : h // f * f, : w // f * f].reshape(n, h // f, f, w // f, f).mean(axis=(2, 4))


def _blur_reference(a, sigma, r=8):
    """Gaussian blur of (N, H, W) with 2 r + 1 normalised taps and edge-replicated borders, as direct sums."""
    k = np.exp(-0.5 * (np.arange(-r, r + 1) / sigma) ** 2)
    k /= k.sum()
    h, w = a.shape[1:]
    pad = np.pad(a.astype(np.float64), ((0, 0), (r, r), (r, r)), mode="edge")
    rows = sum(k[j] * pad[:, j:j + h, :] for j in range(2 * r + 1))
    return sum(k[j] * rows[:, :, j:j + w] for j in range(2 * r + 1))


@pytest.mark.parametrize("kind", ["grey", "rgb-masked", "thermal"])
def test_levels_are_the_grey_images_box_averaged(kind):
    """A level's images are the full-resolution grey images (`grey_images`) box-averaged by its factor (the last
    rows and columns dropped) and blurred (a Gaussian of `blur_px`, edges replicated), with masks as normalised
    convolutions, although the levels apply the grey transform after filtering: on an odd-sized RGB recording
    with masks and on thermal-like counts."""
    from peeropt._refine.objective import grey_images, grey_transform, hard_masks, make_level

    rec, _ = po.plane_recording(width=37, height=22, samples=5, aperture=0.2, distance=3.0,
                                texture=po.random_texture(2, cell=0.05))
    rng = np.random.default_rng(1)
    g = np.asarray(rec.images, np.float32)[..., 0]
    if kind == "rgb-masked":
        rgb = np.stack([g, 0.7 * g + 0.1, 0.5 * g], -1) * 200.0 + rng.normal(0, 4, g.shape + (3,))
        rec = dataclasses.replace(rec, images=np.clip(rgb, 0, 255).astype(np.uint8),
                                  masks=(rng.random(g.shape) > 0.3).astype(np.float32))
    elif kind == "thermal":
        counts = 28000.0 + 300.0 * g + 40.0 * np.arange(len(rec))[:, None, None]
        rec = dataclasses.replace(rec, images=counts.astype(np.uint16)[..., None])
    full = grey_images(rec)
    masks = hard_masks(rec.masks, 0.99)
    for f, blur in ((1, 0.0), (2, 0.0), (3, 0.0), (1, 1.3), (2, 0.7)):
        level = make_level(rec, grey_transform(rec), masks, 2, f, blur)
        h, w = rec.height // f, rec.width // f
        assert (level.width, level.height) == (w, h)
        got = np.asarray(level.images).reshape(len(rec), h, w)
        filt = (lambda a: a) if blur == 0 else (lambda a: _blur_reference(a, blur))  # noqa: E731
        if masks is None:
            np.testing.assert_allclose(got, filt(_box_reference(full, f)), rtol=0, atol=2e-5)
        else:
            al = filt(_box_reference(masks, f))
            ref = np.where(al > 1e-3, filt(_box_reference(full * masks, f)) / np.maximum(al, 1e-3), 0.0)
            np.testing.assert_allclose(got, ref, rtol=0, atol=2e-5)
            np.testing.assert_allclose(np.asarray(level.alpha).reshape(len(rec), h, w), np.clip(al, 0, 1),
                                       rtol=0, atol=1e-6)
    # Contrast units: above the dark level and divided by the mean (masked where there are masks).
    w8 = None if masks is None else np.asarray(rec.masks)
    assert float(np.average(full, weights=w8)) == pytest.approx(1.0, abs=1e-4)
    assert float(np.percentile(full, 1.0)) == pytest.approx(0.0, abs=0.05)


def test_thermal_counts_with_per_frame_offsets_are_refined(truth):
    """Counts on a large offset that drifts from frame to frame (a thermal camera between flat-field
    corrections): with the exposure matched the refinement does as well as on the plain images; comparing the
    values as recorded reads the offsets as misalignment."""
    img = np.asarray(truth.images, np.float32)
    off = np.random.default_rng(5).normal(0.0, 2.0 * float(img.std()), len(truth)).astype(np.float32)
    thermal = dataclasses.replace(truth, images=28000.0 + 100.0 * (img + off[:, None, None, None]))
    noisy = _perturbed(thermal)
    plane = po.Plane.at_distance(DISTANCE)
    out, _ = po.refine_poses(noisy, plane, options=po.RefinePosesOptions(levels=LEVELS))
    raw, _ = po.refine_poses(noisy, plane, options=po.RefinePosesOptions(levels=LEVELS, exposure="none"))
    before = _rms(noisy, thermal)
    assert _rms(out, thermal) < 0.6 * before, (before, _rms(out, thermal))
    assert _rms(raw, thermal) > before, (before, _rms(raw, thermal))


@pytest.mark.parametrize("bad, match", [
    ({"dof": "rotation"}, "dof must be one of"),
    ({"levels": (4, 0)}, "levels"),
    ({"max_rotation": 2.0}, "max_rotation"),
    ({"max_translation": -1.0}, "max_translation"),
    ({"gauge": "none"}, "gauge"),
    ({"rounds": 0}, "rounds"),
    ({"exposure": "auto"}, "exposure must be one of"),
])
def test_bad_options_are_named(bad, match):
    with pytest.raises(po.OptionError, match=match):
        po.RefinePosesOptions(**bad)


def _aos(rec, folder):
    """Write `rec` as an AOS recording (poses/poses.json + images/) and load it back."""
    (folder / "images").mkdir(parents=True)
    (folder / "poses").mkdir()
    entries = []
    for i in range(len(rec)):
        po.write_image(folder / "images" / f"img{i}.png", rec.images[i])
        R, c = rec.rotation[i].T, -rec.rotation[i].T @ rec.translation[i]
        entries.append({"imagefile": f"img{i}.tiff", "M3x4": [[str(v) for v in R[r]] + [str(c[r])] for r in range(3)],
                        "extra": i})
    (folder / "poses" / "poses.json").write_text(json.dumps({"images": entries, "note": "kept"}))
    return po.load_recording(folder, fov_deg=50.0)


def _moved(rec):
    corr = np.zeros((len(rec), 6))
    corr[:, 0] = np.linspace(-0.01, 0.01, len(rec))
    corr[:, 4] = 0.003
    from peeropt._refine.corrections import apply_corrections

    R, t = apply_corrections(rec.rotation, rec.translation, corr)
    return dataclasses.replace(rec, rotation=R, translation=t)


def test_written_poses_round_trip_aos_and_manifest(truth, tmp_path):
    u8 = dataclasses.replace(truth, images=(truth.images * 255).astype(np.uint8))
    aos = _aos(u8, tmp_path / "aos")
    moved = _moved(aos)
    out = po.save_poses(moved, tmp_path / "aos" / "poses" / "refined.json")
    back = po.load_recording(out, fov_deg=50.0)
    np.testing.assert_allclose(back.rotation, moved.rotation, atol=1e-12)
    np.testing.assert_allclose(back.translation, moved.translation, atol=1e-12)
    doc = json.loads(out.read_text())
    assert doc["note"] == "kept" and doc["images"][3]["extra"] == 3
    with pytest.raises(po.OutputExistsError):
        po.save_poses(moved, out)
    with pytest.raises(po.OutputPathError, match=r"\.json"):
        po.save_poses(moved, tmp_path / "x.toml")

    manifest = po.load_recording(po.save_recording(u8, tmp_path / "rec"))
    moved = _moved(manifest)
    out = po.save_poses(moved, tmp_path / "elsewhere" / "refined.toml")
    back = po.load_recording(out)
    np.testing.assert_allclose(back.rotation, moved.rotation, atol=1e-12)
    np.testing.assert_allclose(back.translation, moved.translation, atol=1e-12)
    np.testing.assert_array_equal(back.images, manifest.images)
    po.save_poses(moved, out, force=True)


def test_cli_refines_refuses_existing_output_and_bad_options(truth, tmp_path, capsys):
    rec_dir = tmp_path / "rec"
    po.save_recording(_perturbed(truth), rec_dir)
    out, report = tmp_path / "refined.toml", tmp_path / "report.json"
    args = ["refine-poses", str(rec_dir), "--distance", str(DISTANCE), "--levels", "2,1", "--out", str(out)]
    assert main(args + ["--report", str(report)]) == 0
    refined = po.load_recording(out)
    assert _rms(refined, truth) < _rms(po.load_recording(rec_dir), truth)
    assert json.loads(report.read_text())["levels"] == [2, 1]
    assert "no occluder masks" in capsys.readouterr().out  # the recording has none: the user is told
    assert main(args) == 2
    assert "exists already" in capsys.readouterr().err
    assert main(args[:-1] + [str(tmp_path / "refined.json")]) == 2
    assert "must end in .toml" in capsys.readouterr().err
    assert main(args[:-1] + [str(tmp_path / "o.toml"), "--max-rotation-deg", "100"]) == 2
    assert "max_rotation" in capsys.readouterr().err
    assert main(args[:-1] + [str(tmp_path / "o.toml"), "--levels", "2,x"]) == 2
    assert main(args[:-1] + [str(tmp_path / "o.toml"), "--view", "8"]) == 2
    assert "--view 8" in capsys.readouterr().err
    assert main(args[:-1] + [str(tmp_path / "o.toml"), "--loss", "huber"]) == 2
    assert not (tmp_path / "o.toml").exists()
    # --loss reaches the options (the default "auto": the bounded loss only where the sweep finds occluders)
    from peeropt._cli.main import build_parser
    from peeropt._cli.refine import _options

    parsed = build_parser().parse_args(args + ["--loss", "geman-mcclure"])
    assert _options(parsed).loss == "geman-mcclure"
    assert _options(build_parser().parse_args(args)).loss == po.RefinePosesOptions().loss == "auto"
    # --template likewise (the default is the mean; the median helped on simulated foliage only)
    assert _options(build_parser().parse_args(args + ["--template", "median"])).template == "median"
    assert _options(build_parser().parse_args(args)).template == po.RefinePosesOptions().template == "mean"
    assert main(args[:-1] + [str(tmp_path / "o.toml"), "--template", "trimmed"]) == 2
    assert not (tmp_path / "o.toml").exists()


def test_soft_mask_edges_are_made_hard_before_they_weight_samples():
    from peeropt._refine.objective import hard_masks

    m = np.array([[[0.0, 0.5, 0.995, 1.0]], [[0.3, 0.3, 0.3, 0.3]]], np.float32)
    got = hard_masks(m, 0.99)
    np.testing.assert_array_equal(got[0], [[0.0, 0.0, 1.0, 1.0]])
    np.testing.assert_array_equal(got[1], m[1])  # nothing reaches the threshold: kept as a weighting
    assert hard_masks(m, 0.0) is m and hard_masks(None, 0.99) is None
    with pytest.raises(po.OptionError, match="mask_threshold"):
        po.RefinePosesOptions(mask_threshold=1.5)
