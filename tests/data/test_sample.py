import numpy as np
import pytest

from tissue.data import sample as smp
from tissue.data.sample import FIRST_FRAME, SAMPLE_FPS, SAMPLE_LABEL, sample_sequence, sample_times
from tissue.errors import ParameterError


def test_first_frame_is_the_article_table_row_by_row():
    assert FIRST_FRAME.shape == (3, 3, 3)
    np.testing.assert_array_equal(FIRST_FRAME[0, 0], [2.449, -5.161, 43.124])  # point 1
    np.testing.assert_array_equal(FIRST_FRAME[1, 1], [5.550, -2.241, 41.133])  # point 5
    np.testing.assert_array_equal(FIRST_FRAME[2, 0], [2.612, 0.480, 40.384])  # point 7
    np.testing.assert_array_equal(FIRST_FRAME[2, 2], [8.581, 0.434, 40.607])  # point 9


def test_sequence_shape_start_and_label():
    seq = sample_sequence()
    assert seq.shape == (800, 3, 3, 3) and seq.dtype == np.float64
    assert (seq[0] == FIRST_FRAME).all()
    assert SAMPLE_FPS == 40 and "synthetic" in SAMPLE_LABEL.lower()
    assert "synthetic" in smp.__doc__.lower()
    np.testing.assert_allclose(sample_times(800)[-1], 799 / 40)


def test_exactly_periodic_and_deterministic():
    a = sample_sequence(1700)
    assert (a[800:1600] == a[:800]).all()
    assert (a[1600:] == a[:100]).all()
    assert (sample_sequence(800) == a[:800]).all()
    assert not (a[400] == a[0]).all()


def test_motion_is_a_few_millimetres_and_smooth():
    seq = sample_sequence()
    disp = np.linalg.norm(seq - seq[0], axis=-1)
    assert 1.0 < disp.max() < 5.0
    step = np.linalg.norm(np.diff(seq, axis=0), axis=-1).max()
    assert step < 1.0  # < 1 mm between frames at 40 fps
    # smooth: band-limited to the 3rd cardiac harmonic (3.6 Hz), nothing above 4 Hz
    spectrum = np.abs(np.fft.rfft(seq - seq.mean(axis=0), axis=0)) ** 2
    freqs = np.fft.rfftfreq(800, d=1 / SAMPLE_FPS)
    assert spectrum[freqs > 4.0].sum() < 1e-20 * spectrum.sum()


def test_cardiac_and_respiratory_frequencies():
    z = sample_sequence()[:, 1, 1, 2]
    spectrum = np.abs(np.fft.rfft(z - z.mean()))
    freqs = np.fft.rfftfreq(800, d=1 / SAMPLE_FPS)
    top = sorted(np.argsort(spectrum)[-2:])
    assert {round(float(freqs[k]), 3) for k in top} == {0.25, 1.2}
    harm = spectrum[np.argmin(np.abs(freqs - 2.4))]
    assert harm > 0.05 * spectrum.max()  # cardiac harmonics present


def test_finer_lattices_follow_the_same_surface_and_motion():
    coarse = sample_sequence(50)
    fine = sample_sequence(50, 5, 5)
    np.testing.assert_allclose(fine[:, ::2, ::2], coarse, atol=1e-12)
    s8 = sample_sequence(10, 8, 8)
    assert s8.shape == (10, 8, 8, 3) and np.isfinite(s8).all()


def test_bad_arguments():
    with pytest.raises(ParameterError, match="n_frames"):
        sample_sequence(0)
    with pytest.raises(ParameterError, match="lattice m"):
        sample_sequence(10, 1, 3)
