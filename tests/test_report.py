"""A small report as a regression guard on accuracy and fidelity (never on timings)."""

import json

import numpy as np
import pytest

from crowdface.crowd import Crowd, CrowdSpec
from crowdface.pipeline import generate_crowd
from crowdface.report.analysis import build_report
from crowdface.report.pages import write_report


@pytest.fixture(scope="module")
def report_crowd(tmp_path_factory):
    out = tmp_path_factory.mktemp("report") / "guard"
    generate_crowd(CrowdSpec(name="guard", size=160, female_percent=50, mix={"niosh2003-white": 100}, seed=11),
                   out, formats=[], gallery=False, contact_sheet=False)
    return out


def test_report_plots_correlations(report_crowd):
    from PIL import Image

    index = write_report(report_crowd)
    # Two matrices side by side (crowd, population) in a diverging colour map: wide, and colourful.
    image = Image.open(index.parent / "correlations.png").convert("RGB")
    assert image.width > 1.6 * image.height > 500
    pixels = np.asarray(image).reshape(-1, 3).astype(int)
    reds = ((pixels[:, 0] - pixels[:, 2]) > 60).mean()
    assert reds > 0.05  # positive correlations drawn red: the crowd's measures do correlate
    page = index.read_text()
    assert '<img src="correlations.png"' in page and "<table>" in page


def test_report_thresholds(report_crowd):
    report = build_report(Crowd.load(report_crowd))
    report.pop("_arrays")
    # A member is its landmarks: its meshes measure what it requests (stored to 0.1 um).
    assert np.mean([a["mean_abs_mm"] for a in report["accuracy"]]) < 0.01
    assert max(a["max_abs_mm"] for a in report["accuracy"]) < 0.05
    measured = [r for r in report["fidelity"] if not r["derived"]]
    assert len(measured) >= 20
    for r in measured:
        assert abs(r["mean_diff_sd"]) < 0.4, r
        assert 0.7 < r["sd_ratio"] < 1.3, r
        assert r["ks"] < 0.2, r
    for c in report["correlations"]:
        # 80 members per sex: a sample correlation's SE is up to 1/sqrt(79) = 0.11, so noise alone
        # gives a mean |difference| near 0.09; 0.15 flags a structure that is really off.
        assert c["mean_abs_diff"] < 0.15, c
    p = report["plausibility"]
    assert p["share_within_3sd"] > 0.8
    assert p["max_eyeball_penetration_mm"] == 0.0  # the lids slide over the globes
    assert p["members_with_flips"] == 0
    # cdl (condylion) is in the landmark set but in no measurement: none of its axes is constrained.
    for group, axes in report["unconstrained_axes"].items():
        assert {"cdl_l.x", "cdl_l.y", "cdl_l.z"} <= set(axes), group
    d = report["diversity"]
    assert d["mm_nn_rms"]["min"] > 0.1  # no two members the same face
    assert set(d["samplers"]) == {"gaussian", "thesis"}
    # Ages: NIOSH's own (18-66), and the crowd changes with age as the records do: 80 members
    # per sex give a slope's SE of about a third of the records' own (head breadth: 0.06 mm a
    # year), so each crowd slope lies within 4 of its SEs.
    ages = {g["sex"]: g for g in report["ages"]}
    assert set(ages) == {"female", "male"}
    for g in ages.values():
        assert 18 <= g["age_min"] < 25 and 50 < g["age_max"] <= 66 and abs(g["age_mean"] - g["reference_age"]) < 4
        assert {t["measure"] for t in g["trends"]} >= {"eu-eu", "zy-zy", "stature", "weight"}
        assert all(abs(t["difference_se"]) < 4 for t in g["trends"]), [t for t in g["trends"] if abs(t["difference_se"]) >= 4]


def test_report_files(small_crowd):
    out, _doc = small_crowd
    index = write_report(out)
    html = index.read_text()
    assert "Measurement accuracy" in html and "<table>" in html
    folder = index.parent
    for name in ("report.md", "report.json", "accuracy.png", "histograms.png", "diversity_z.png",
                 "diversity_mm.png", "closest_pair.png"):
        assert (folder / name).stat().st_size > 0, name
    data = json.loads((folder / "report.json").read_text())
    assert len(data["members"]) == 12 and len(data["accuracy"]) > 60
