"""`slopemap change` on two processed maps: change.json, dod.tif on the old DEM's grid, dod.png, the page, the CLI.

Both maps come from the session's processed `tiny` flight (real SfM on rendered photos): the flight
against itself (nothing changed, nothing may be flagged), and against a copy with a pit dug into its
cloud and DEM, whose volume is known on the DEM's grid. The change maths are `align.align_maps` and
`change.compute_change` where they are installed; where not yet, a plain stand-in (identity alignment,
cell-by-cell difference) takes their place, so these tests check the products either way.
"""

from __future__ import annotations

import importlib
import json
import shutil
import subprocess
import sys
import types
from pathlib import Path

import numpy as np
import pytest

from slopemap.pipeline import terrain as T
from slopemap.pipeline.confs import get_conf
from slopemap.pipeline.errors import ChangeError
from slopemap.pipeline.products import read_ply, write_ply

PIT = {"x": -4.0, "y": 3.5, "radius_m": 2.5, "depth_m": 0.8}
"""A cosine-shaped pit, 4.7 m³ analytically: over the 5 m³ the volume target speaks of, within the tiny map."""


def _pit_depth(x, y) -> np.ndarray:
    r = np.hypot(np.asarray(x) - PIT["x"], np.asarray(y) - PIT["y"]) / PIT["radius_m"]
    return np.where(r < 1, PIT["depth_m"] * 0.5 * (1 + np.cos(np.pi * np.minimum(r, 1))), 0.0)


# -- the change maths, or a stand-in until they are installed --------------------------------------------

def _standin_modules():
    from slopemap.pipeline.site_map import resample_dem

    def align_maps(old, new, conf):
        return types.SimpleNamespace(method="markers", new_to_old=np.eye(4), rms_m=0.0, stable_cells=int(
            np.isfinite(old.dem.heights).sum()), stable_fraction=1.0, machine_moved=False,
            machine_shift_m=(0.0, 0.0, 0.0), machine_turn_deg=0.0, machine_tilt_change_deg=0.0, trustworthy=True,
            reason="", seed="identity")

    def compute_change(old, new, a, conf):
        h = resample_dem(new.dem, a.new_to_old, old.dem)
        dod = h - old.dem.heights
        thr = np.full(dod.shape, conf["change"]["min_detectable_m"])
        changed = np.isfinite(dod) & (np.abs(dod) >= thr)
        cell = old.dem.cell_m ** 2
        d = np.nan_to_num(dod)  # volumes over every cell: the pit's skirt under the threshold counts
        cut, fill = float(-d[d < 0].sum() * cell), float(d[d > 0].sum() * cell)
        g = types.SimpleNamespace(x_min=old.dem.x_min, y_max=old.dem.y_max, cell_m=old.dem.cell_m, shape=dod.shape)
        over = np.zeros(dod.shape, bool)
        return types.SimpleNamespace(
            grid=g, dod=dod, threshold_m=thr, changed=changed, cut_m3=cut, fill_m3=fill, net_m3=fill - cut,
            volume_sigma_m3=0.0, regions=[], compared_area_m2=float(np.isfinite(dod).sum() * cell),
            changed_area_m2=float(changed.sum() * cell), slope_old=old.slope, slope_new=old.slope,
            slope_now_over_limit=over, alignment=a, climb_limit_deg=old.climb_limit_deg,
            to_json_dict=lambda: {"cut_m3": cut, "fill_m3": fill, "net_m3": fill - cut, "volume_sigma_m3": 0.0,
                                  "compared_area_m2": float(np.isfinite(dod).sum() * cell),
                                  "changed_area_m2": float(changed.sum() * cell), "regions": []})

    align = types.ModuleType("slopemap.pipeline.align")
    align.align_maps = align_maps
    change = types.ModuleType("slopemap.pipeline.change")
    change.compute_change = compute_change
    return align, change


@pytest.fixture
def change_maths(monkeypatch):
    """"real" where pipeline/align.py and pipeline/change.py are installed, else "stand-in" (patched in)."""
    try:
        importlib.import_module("slopemap.pipeline.align")
        importlib.import_module("slopemap.pipeline.change")
        return "real"
    except ImportError:
        import slopemap.pipeline as pkg

        align, change = _standin_modules()
        for name, mod in (("align", align), ("change", change)):
            monkeypatch.setitem(sys.modules, f"slopemap.pipeline.{name}", mod)
            monkeypatch.setattr(pkg, name, mod, raising=False)
        return "stand-in"


# -- the maps ----------------------------------------------------------------------------------------------

def _copy(out: Path, d: Path, flight_id: str, later_s: float) -> Path:
    shutil.copytree(out, d, ignore=shutil.ignore_patterns("work", "features", "products.mcap"))
    r = json.loads((d / "report.json").read_text())
    r["flight_id"] = flight_id
    r["input"]["time"]["start_ns"] += int(later_s * 1e9)
    (d / "report.json").write_text(json.dumps(r))
    return d


@pytest.fixture(scope="module")
def maps(processed, tmp_path_factory):
    """(old folder, same flight again, the flight with the pit dug, the pit's volume on the DEM's grid)."""
    _, out, _, _ = processed
    base = tmp_path_factory.mktemp("change-maps")
    same = _copy(out, base / "same", "sim-tiny-again", 3600)
    dug = _copy(out, base / "dug", "sim-tiny-dug", 7200)
    xyz, rgb = read_ply(dug / "cloud.ply")
    xyz[:, 2] -= _pit_depth(xyz[:, 0], xyz[:, 1])
    write_ply(dug / "cloud.ply", xyz, rgb)
    with np.load(dug / "dem.npz") as z:
        arrays = {k: z[k] for k in z.files}
    dem = T.Dem(arrays["heights"], arrays["counts"], float(arrays["x_min"]), float(arrays["y_max"]),
                float(arrays["cell_m"]))
    X, Y = dem.centres()
    depth = _pit_depth(X, Y)
    arrays["heights"] = arrays["heights"] - depth
    np.savez_compressed(dug / "dem.npz", **arrays)
    measured = np.isfinite(dem.heights)
    assert depth[measured].sum() > 0.95 * depth.sum(), "the pit must lie on measured ground"
    return out, same, dug, float(depth[measured].sum() * dem.cell_m ** 2)


def _conf():
    return get_conf("fast")


def test_the_same_flight_twice_is_no_change(maps, tmp_path, change_maths):
    from slopemap.pipeline.change_run import run_change

    old, same, _, _ = maps
    res = run_change(old, same, tmp_path / "c", _conf())
    doc = json.loads((tmp_path / "c" / "change.json").read_text())
    assert doc["status"] == "ok" and doc["schema"] == "slopemap.change/1"
    assert doc["old_flight"]["id"] == "sim-tiny" and doc["new_flight"]["id"] == "sim-tiny-again"
    assert doc["new_flight"]["time_ns"] - doc["old_flight"]["time_ns"] == 3600 * 10 ** 9
    assert not np.asarray(res.changed).any() and doc["regions"] == []
    assert abs(doc["cut_m3"]) < 0.05 and abs(doc["fill_m3"]) < 0.05
    assert doc["alignment"]["trustworthy"] and doc["machine"]["moved"] is False
    seam = doc["site_map"]["seam"]
    assert seam["median_step_m"] in (None, 0.0) or abs(seam["median_step_m"]) < 0.01
    for f in ("dod.tif", "dod.png", "change.html", "site_dem.tif", "site_dem.npz"):
        assert (tmp_path / "c" / f).stat().st_size > 0, f


def test_a_dug_pit_is_measured_within_3_percent(maps, tmp_path, change_maths):
    from slopemap.pipeline.change_run import run_change

    old, _, dug, truth_m3 = maps
    run_change(old, dug, tmp_path / "c", _conf())
    doc = json.loads((tmp_path / "c" / "change.json").read_text())
    print(f"pit: truth {truth_m3:.3f} m³, measured cut {doc['cut_m3']:.3f} m³ fill {doc['fill_m3']:.3f} m³ "
          f"({change_maths} change maths)")
    assert truth_m3 > 4.0
    assert doc["cut_m3"] == pytest.approx(truth_m3, rel=0.03)
    assert doc["fill_m3"] < 0.03 * truth_m3
    if change_maths == "real":
        cuts = [r for r in doc["regions"] if r["kind"] == "cut"]
        assert len(cuts) == 1 and np.hypot(cuts[0]["centroid_w"][0] - PIT["x"], cuts[0]["centroid_w"][1] - PIT["y"]) < 0.5


def test_dod_tif_is_on_the_dem_tif_grid(maps, tmp_path, change_maths):
    rasterio = pytest.importorskip("rasterio")
    from slopemap.pipeline.change_run import run_change

    old, _, dug, _ = maps
    run_change(old, dug, tmp_path / "c", _conf())
    with rasterio.open(old / "dem.tif") as dem, rasterio.open(tmp_path / "c" / "dod.tif") as dod:
        assert dod.crs == dem.crs and dod.transform == dem.transform and dod.shape == dem.shape
        assert dod.count == 3 and dod.dtypes[0] == "float32"
        d = dod.read(1)
        assert np.nanmin(d) < -0.6 and np.isfinite(d).sum() > 1000
        assert set(np.unique(dod.read(2)[np.isfinite(dod.read(2))])) <= {0.0, 1.0}
        assert dod.units[0] == "m" and dod.units[2] == "m" and dod.units[1] not in ("m", "metre", "")
    with rasterio.open(old / "dem.tif") as dem, rasterio.open(tmp_path / "c" / "site_dem.tif") as site:
        assert site.crs == dem.crs and site.transform == dem.transform and site.count == dem.count
        a, b = dem.read(1), site.read(1)
        far = np.isfinite(a) & np.isfinite(b)
        # The site map is the dug flight put in: the pit's cells lower, the same vertical reference elsewhere.
        assert np.nanmin(b - a) < -0.6 and np.median(np.abs(b - a)[far]) < 0.01
    gdalinfo = shutil.which("gdalinfo")
    if gdalinfo:
        info = subprocess.run([gdalinfo, str(tmp_path / "c" / "dod.tif")], capture_output=True, text=True, timeout=60)
        assert info.returncode == 0 and "Band 3" in info.stdout


def test_the_change_page_in_chromium(maps, tmp_path, change_maths):
    from harness.chromium import render, visible_text
    from slopemap.pipeline.change_run import run_change

    old, _, dug, _ = maps
    run_change(old, dug, tmp_path / "c", _conf())
    shown = render(tmp_path / "c" / "change.html", tmp_path)
    text = visible_text(shown.dom)
    print(f"screenshot: {shown.screenshot}")
    assert shown.hosts == set()
    assert "What changed since sim-tiny" in text and "dug out (cut)" in text and "m³" in text
    assert "lined up through the machine's markers" in text or "lined up on the ground" in text
    assert "data-key='dod'" in shown.dom or 'data-key="dod"' in shown.dom
    assert "{W}" not in text and "Traceback" not in text


def test_the_flight_report_shows_the_change_section(maps, tmp_path, change_maths):
    from slopemap.pipeline.change_run import run_change
    from slopemap.pipeline.report_html import write_report_html

    old, _, dug, _ = maps
    run_change(old, dug, tmp_path / "c", _conf())
    r = json.loads((dug / "report.json").read_text())
    r["change"] = json.loads((tmp_path / "c" / "change.json").read_text())
    write_report_html(tmp_path / "report.html", r, {})
    page = (tmp_path / "report.html").read_text()
    assert "What changed since sim-tiny" in page and "class='volumes'" in page


def test_an_untrustworthy_alignment_is_refused_and_written(maps, tmp_path, change_maths, monkeypatch):
    import slopemap.pipeline.align as align
    from slopemap.pipeline.change_run import run_change

    old, _, dug, _ = maps
    real = align.align_maps

    def bad(o, n, conf):
        a = real(o, n, conf)
        return types.SimpleNamespace(**{**vars(a), "trustworthy": False, "rms_m": 0.23,
                                        "reason": "too little stable ground"})

    monkeypatch.setattr(align, "align_maps", bad)
    with pytest.raises(ChangeError) as e:
        run_change(old, dug, tmp_path / "c", _conf())
    assert e.value.code == "not_aligned" and "230 mm" in e.value.reason
    doc = json.loads((tmp_path / "c" / "change.json").read_text())
    assert doc["status"] == "refused" and doc["code"] == "not_aligned" and "too little stable ground" in doc["reason"]
    assert "Not compared" in (tmp_path / "c" / "change.html").read_text()


def test_maps_of_different_sites_are_refused(maps, tmp_path, change_maths):
    from slopemap.pipeline.change_run import run_change

    old, _, _, _ = maps
    far = _copy(old, tmp_path / "far", "elsewhere", 60)
    r = json.loads((far / "report.json").read_text())
    r["georeference"]["origin_lat_deg"] += 0.1  # 11 km north
    (far / "report.json").write_text(json.dumps(r))
    with pytest.raises(ChangeError, match="not the same site") as e:
        run_change(old, far, tmp_path / "c", _conf())
    assert e.value.code == "different_sites"
    assert json.loads((tmp_path / "c" / "change.json").read_text())["code"] == "different_sites"


# -- the command ---------------------------------------------------------------------------------------------

def test_slopemap_change_prints_the_summary(maps, tmp_path, change_maths, capsys):
    from slopemap.pipeline.cli import main_change

    old, _, dug, truth = maps
    assert main_change([str(old), str(dug), "--out", str(tmp_path / "c")]) == 0
    out = capsys.readouterr().out
    assert "cut " in out and "m³" in out and "machine not moved" in out and "RMS" in out


@pytest.mark.parametrize("case, code", [("not_a_map", "not_a_map"), ("missing", "not_a_map"),
                                        ("out_is_file", "bad_out")])
def test_slopemap_change_bad_input_is_one_line(maps, tmp_path, change_maths, capsys, case, code):
    from slopemap.pipeline.cli import main_change

    old, _, _, _ = maps
    other, out = tmp_path / "empty", tmp_path / "c"
    other.mkdir()
    if case == "missing":
        other = tmp_path / "nowhere"
    if case == "out_is_file":
        other, out = old, tmp_path / "file"
        out.write_text("x")
    assert main_change([str(old), str(other), "--out", str(out)]) == 1
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"change: {code}: ") and "\n" not in err and "Traceback" not in err
    if code == "not_a_map":  # nothing silent: the refusal is in change.json too
        doc = json.loads((out / "change.json").read_text())
        assert doc["status"] == "refused" and doc["code"] == code and doc["new_flight"]["dir"] == str(other)


def test_the_installed_command_refuses_a_folder_that_is_no_map(tmp_path):
    (tmp_path / "a").mkdir()
    p = subprocess.run([sys.executable, "-m", "slopemap.daemon.cli", "change", str(tmp_path / "a"),
                        str(tmp_path / "a"), "--out", str(tmp_path / "c")], capture_output=True, text=True, timeout=120)
    assert p.returncode == 1, p.stderr
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("change: not_a_map: ") and "no report.json" in lines[0]


def test_a_flight_over_half_the_site_updates_that_half_of_the_site_map(maps, tmp_path, change_maths):
    """The new flight saw only the ground west of x = 0 (cloud and DEM cut there): the site map is the old
    map with the west half from the new flight, and the seam runs along x = 0 with no height step."""
    from slopemap.pipeline.change_run import run_change

    old, _, _, _ = maps
    half = _copy(old, tmp_path / "half", "sim-tiny-west", 600)
    xyz, rgb = read_ply(half / "cloud.ply")
    west = xyz[:, 0] < 0
    write_ply(half / "cloud.ply", xyz[west], rgb[west])
    with np.load(half / "dem.npz") as z:
        arrays = {k: z[k] for k in z.files}
    cell, x_min = float(arrays["cell_m"]), float(arrays["x_min"])
    east = x_min + (np.arange(arrays["heights"].shape[1]) + 0.5) * cell >= 0
    arrays["heights"][:, east] = np.nan
    arrays["confidence"][:, east] = T.EMPTY
    np.savez_compressed(half / "dem.npz", **arrays)
    run_change(old, half, tmp_path / "c", _conf())
    doc = json.loads((tmp_path / "c" / "change.json").read_text())
    seam = doc["site_map"]["seam"]
    with np.load(old / "dem.npz") as z:
        rows_measured = int((np.isfinite(z["heights"][:, ~east][:, -1]) & np.isfinite(z["heights"][:, east][:, 0])).sum())
    print(f"half flight: seam {seam['length_m']:.2f} m ({seam['edges']} edges; {rows_measured} rows measured "
          f"on both sides of x = 0), median step {seam['median_step_m']}")
    assert 0.3 < doc["site_map"]["new_covers_fraction"] < 0.7
    assert seam["edges"] >= 0.9 * rows_measured and seam["length_m"] < 1.6 * rows_measured * cell
    assert abs(seam["median_step_m"]) < 0.01
    with np.load(tmp_path / "c" / "site_dem.npz") as s, np.load(old / "dem.npz") as o:
        np.testing.assert_array_equal(s["heights"][:, east], o["heights"][:, east])
    assert doc["regions"] == []


@pytest.mark.parametrize("case", ["out_is_old", "out_is_new", "out_inside_old", "same_folder", "same_flight"])
def test_slopemap_change_refuses_an_out_in_a_map_or_one_flight_twice(maps, tmp_path, change_maths, capsys, case):
    """--out in either map folder would mix the change's files into a map's; one flight against itself
    is no change between flights: each is one line, exit 1, and the map folders are left as they were."""
    from slopemap.pipeline.cli import main_change

    old, _, dug, _ = maps
    new, out = dug, tmp_path / "c"
    if case == "out_is_old":
        out = old
    elif case == "out_is_new":
        out = Path(str(dug) + "/")
    elif case == "out_inside_old":
        out = old / "sub" / "c"
    elif case == "same_folder":
        new = Path(str(old) + "/.")
    elif case == "same_flight":
        new = tmp_path / "copy"
        shutil.copytree(old, new, ignore=shutil.ignore_patterns("work", "features", "products.mcap"))
    before = sorted(p.name for p in old.iterdir()), sorted(p.name for p in dug.iterdir())
    assert main_change([str(old), str(new), "--out", str(out)]) == 1
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "Traceback" not in err, err
    if case.startswith("out_"):
        assert err.startswith("change: bad_out: ") and "map" in err, err
        assert not (old / "sub").exists()
    else:
        assert err.startswith("change: same_flight: "), err
        assert json.loads((out / "change.json").read_text())["status"] == "refused"
    assert (sorted(p.name for p in old.iterdir()), sorted(p.name for p in dug.iterdir())) == before


def test_a_refused_rerun_leaves_no_rasters_of_the_last_run(maps, tmp_path, change_maths):
    """A rerun into the same --out that is refused removes the last run's products (never leaving its DoD
    beside a "refused" change.json) and nothing else there."""
    from slopemap.pipeline.cli import main_change

    old, _, dug, _ = maps
    out, empty = tmp_path / "c", tmp_path / "empty"
    empty.mkdir()
    assert main_change([str(old), str(dug), "--out", str(out)]) == 0
    assert (out / "dod.tif").is_file() and (out / "site_dem.npz").is_file()
    (out / "notes.txt").write_text("the crew's own file")
    (out / "dod.png.keep").write_text("not ours either")
    assert main_change([str(old), str(empty), "--out", str(out)]) == 1
    assert json.loads((out / "change.json").read_text())["status"] == "refused"
    assert sorted(p.name for p in out.iterdir()) == ["change.html", "change.json", "dod.png.keep", "notes.txt"]


def test_the_change_step_puts_the_change_in_the_new_flights_report(maps, tmp_path):
    """The daemon's change step (the real child) adds the change to the new flight's report.json and
    re-renders its report.html with the change section; the map's own parts stay."""
    old, _, dug, _ = maps
    new = tmp_path / "new"
    shutil.copytree(dug, new)
    p = subprocess.run([sys.executable, "-m", "slopemap.pipeline.change_child", str(old), str(new),
                        str(new / "change"), "fast"], capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    r = json.loads((new / "report.json").read_text())
    assert r["change"]["status"] == "ok" and r["change"]["old_flight"]["id"] == "sim-tiny"
    assert r["change"]["cut_m3"] == json.loads((new / "change" / "change.json").read_text())["cut_m3"]
    assert r["status"] == json.loads((dug / "report.json").read_text())["status"]
    page = (new / "report.html").read_text()
    assert "What changed since sim-tiny" in page and "class='volumes'" in page
    before = (dug / "report.html").read_text()
    assert "What changed" not in before and page.count("base64,") >= before.count("base64,") > 0  # pictures kept


def test_the_change_page_says_where_the_machine_went_and_what_grey_is(tmp_path):
    from slopemap.pipeline.report_html import write_change_html

    doc = {"status": "ok", "old_flight": {"id": "a"}, "cut_m3": 0.0, "fill_m3": 0.5, "net_m3": 0.5,
           "volume_sigma_m3": 0.02, "regions": [], "picture": {"scale_m": 0.5},
           "machine": {"moved": True, "shift_m": [-1.511, 2.594, 0.248], "horizontal_shift_m": 3.002,
                       "turn_deg": 20.0, "tilt_change_deg": 0.1}}
    from slopemap.pipeline.pictures import png_bytes

    write_change_html(tmp_path / "change.html", doc, png_bytes(np.zeros((4, 4, 3), np.uint8)))
    page = (tmp_path / "change.html").read_text()
    assert "3.00 m towards the north-west (1.5 m west, 2.6 m north)" in page, page
    assert "turned 20.0° anticlockwise" in page
    assert "<tr><th></th><th></th></tr>" not in page.replace("\n", "")
    assert "footprint" in page
    doc["machine"] = {**doc["machine"], "shift_m": [2.0, -0.1, 0.0], "horizontal_shift_m": 2.0, "turn_deg": -5.0}
    write_change_html(tmp_path / "change.html", doc, None)
    page = (tmp_path / "change.html").read_text()
    assert "2.00 m towards the east (2.0 m east, 0.1 m south)" in page and "turned 5.0° clockwise" in page
