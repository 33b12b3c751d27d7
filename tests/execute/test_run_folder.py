"""The run folder's CSV files keep every number exactly (epoch stamps included)."""

import numpy as np

from kinlearn.execute.run_folder import _csv


def test_csv_numbers_read_back_exactly(tmp_path):
    rows = np.array([[1.8e9 + 0.0123456789, -0.1, np.nan], [1.8e9 + 0.005, 1e-300, np.inf]])
    path = tmp_path / "x.csv"
    _csv(path, ["t", "a", "b"], rows)
    back = np.loadtxt(path, delimiter=",", skiprows=1)
    np.testing.assert_array_equal(back, rows)
    assert np.diff(back[:, 0])[0] != 0.0
