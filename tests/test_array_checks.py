"""The one shape check: named dims bind across calls, messages say expected vs actual."""

import numpy as np
import pytest
import torch

from autosynth.array_checks import ShapeError, check_shape
from autosynth.errors import InputError


def test_named_dims_bind_and_are_returned():
    dims = check_shape(np.zeros((2, 5, 3)), "B N 3", "src")
    assert dims == {"B": 2, "N": 5}
    assert check_shape(torch.zeros(2, 7, 3), "B M 3", "tgt", dims) == {"B": 2, "N": 5, "M": 7}


def test_mismatch_names_argument_pattern_and_shape():
    dims = check_shape(np.zeros((2, 5, 3)), "B N 3", "src")
    with pytest.raises(ShapeError, match=r"tgt: expected shape \(B, M, 3\), got \(4, 7, 3\): B = 4 here but 2 elsewhere"):
        check_shape(np.zeros((4, 7, 3)), "B M 3", "tgt", dims)
    with pytest.raises(ShapeError, match=r"dimension 2 is 2, not 3"):
        check_shape(np.zeros((2, 5, 2)), "B N 3", "src")
    with pytest.raises(ShapeError, match=r"2 dimensions instead of 3"):
        check_shape(np.zeros((5, 3)), "B N 3", "src")


def test_ellipsis_and_wildcard():
    assert check_shape(np.zeros((4, 2, 3, 3)), "... 3 3", "R") == {}
    check_shape(np.zeros((3, 3)), "... 3 3", "R")
    with pytest.raises(ShapeError, match="at least 2"):
        check_shape(np.zeros(3), "... 3 3", "R")
    assert check_shape(np.zeros((9, 3)), "* 3") == {}


def test_is_the_bad_input_type_and_reads_sequences():
    assert issubclass(ShapeError, InputError) and issubclass(ShapeError, ValueError)
    assert check_shape([[0.0, 1.0, 2.0]] * 4, "N 3", "pts") == {"N": 4}
    with pytest.raises(ShapeError, match="not an array"):
        check_shape([[0.0, 1.0], [2.0]], "N 2", "pts")
