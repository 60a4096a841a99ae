import numpy as np

from crowdface.anthropometry.measurements import REGIONS, load_measurement_set
from crowdface.geometry.basemesh import base_values


def test_measurement_set_shape():
    mset = load_measurement_set()
    assert 65 <= len(mset) <= 80
    assert len(set(mset.ids)) == len(mset.ids)
    for m in mset.measurements:
        assert m.axis in ("x", "y", "z", "3d")
        assert m.region in REGIONS
        if m.pair:
            other = mset.get(m.pair)
            assert other.pair == m.id and other.axis == m.axis
    codes = {lm.code for lm in mset.landmarks}
    for code in "v tr g op n se prn sn ls sto li sl pg gn eu ft zy cdl go t sci os ps en p ex pi or ac al sbal cph ch sa pra obs pa sba obi".split():
        assert code in codes


def test_every_base_value_is_positive_and_symmetric():
    values = base_values(None, None, load_measurement_set())
    mset = load_measurement_set()
    assert all(values[mid] > 0 for mid in mset.ids)
    for m in mset.measurements:
        if m.side == "l":
            assert abs(values[m.id] - values[m.pair]) < 1e-6  # the base mesh is mirrored exactly


def test_axis_measure_is_coordinate_difference():
    mset = load_measurement_set()
    X = np.zeros((len(mset.landmark_ids), 3))
    X[mset.landmark_index["en_l"]] = [16.0, 0, 0]
    X[mset.landmark_index["en_r"]] = [-16.0, 0, 0]
    values = mset.measure(X)
    assert values[mset.ids.index("en-en")] == 32.0
