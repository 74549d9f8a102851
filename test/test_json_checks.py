"""The shared JSON checks: keys, JSON types, finite arrays, ids, strict parsing."""

import numpy as np
import pytest

from reach_common.json_checks import (
    check_keys, finite_matrix, finite_number, finite_vector, identifier, load_json,
    MAX_JSON_INT, non_negative_int, number_list, number_rows, require, stamp_seconds,
)


class BadInput(ValueError):
    pass


class TooLarge(ValueError):
    pass


class Unknown(ValueError):
    pass


def test_keys_and_json_types_raise_the_callers_class():
    data = {'a': 1, 'b': [1.0, 2], 'c': 'x'}
    check_keys(data, ('a', 'b', 'c'), '', BadInput)
    with pytest.raises(BadInput, match=r"missing key\(s\) \['top.d'\]"):
        check_keys(data, ('a', 'b', 'c', 'd'), 'top.', BadInput, Unknown)
    with pytest.raises(Unknown, match=r"unknown key\(s\) \['c'\]"):
        check_keys(data, ('a', 'b'), '', BadInput, Unknown)
    assert require(data, 'a', int, '', BadInput) == 1
    with pytest.raises(BadInput, match='a of JSON type number, got boolean'):
        require({'a': True}, 'a', (int, float), '', BadInput)
    with pytest.raises(BadInput, match='c of JSON type array, got string'):
        require(data, 'c', list, '', BadInput)
    with pytest.raises(BadInput, match=r'b\[1\] of JSON type number, got string'):
        number_list([1.0, 'x'], 'b', BadInput)
    with pytest.raises(BadInput, match='b as 3 numbers, got 2'):
        number_list([1.0, 2.0], 'b', BadInput, length=3)
    with pytest.raises(BadInput, match=r'r\[1\] as an array of 3 numbers, got an array of 2'):
        number_rows([[1, 2, 3], [1, 2]], 'r', 3, BadInput)


def test_arrays_numbers_and_ids():
    vector = finite_vector([1, 2, 3], 'v', 3, BadInput)
    assert vector.dtype == np.float64 and not vector.flags.writeable
    with pytest.raises(BadInput, match=r'finite v, got nan at index \(1,\)'):
        finite_vector([1.0, float('nan')], 'v', None, BadInput)
    assert finite_matrix([], 'm', None, 6, BadInput).shape == (0, 6)
    with pytest.raises(BadInput, match=r'm of shape \(2, 3\), got \(1, 3\)'):
        finite_matrix([[1, 2, 3]], 'm', 2, 3, BadInput)
    assert finite_number(2, 'x', BadInput, 0.0, True) == 2.0
    with pytest.raises(BadInput, match='x > 0, got 0.0'):
        finite_number(0.0, 'x', BadInput, 0.0, True)
    with pytest.raises(BadInput, match='x as an integer'):
        non_negative_int(True, 'x', BadInput)
    assert identifier('subject_01', 'person_id', BadInput) == 'subject_01'
    with pytest.raises(BadInput, match='person_id of 1-64 characters'):
        identifier('../etc', 'person_id', BadInput)


def test_strict_parsing():
    assert load_json(b'{"a": [1, 2.5]}', 100, BadInput) == {'a': [1, 2.5]}
    with pytest.raises(TooLarge, match='at most 10 bytes, got 11'):
        load_json(' ' * 11, 10, BadInput, TooLarge)
    with pytest.raises(BadInput, match='JSON constant NaN'):
        load_json('[NaN]', 100, BadInput)
    with pytest.raises(BadInput, match="'a' twice"):
        load_json('{"a": 1, "a": 2}', 100, BadInput)
    with pytest.raises(BadInput, match='UTF-8'):
        load_json(b'\xff', 100, BadInput)
    with pytest.raises(BadInput, match='valid JSON'):
        load_json('{', 100, BadInput)


def test_an_id_with_a_trailing_newline_is_refused():
    # It would name the file 'p01\n.json'.
    with pytest.raises(BadInput, match='person_id of 1-64 characters'):
        identifier('p01\n', 'person_id', BadInput)


def test_huge_numbers_are_refused_before_arithmetic():
    # A 5000-digit integer: Python's int() would raise a bare ValueError.
    with pytest.raises(BadInput, match='at most 20 digits, got one of 5000'):
        load_json('[' + '9' * 5000 + ']', 10_000, BadInput)
    assert load_json('[-9223372036854775808]', 100, BadInput) == [-2**63]
    assert non_negative_int(MAX_JSON_INT, 'x', BadInput) == MAX_JSON_INT
    with pytest.raises(BadInput, match='x <= 9007199254740991'):
        non_negative_int(MAX_JSON_INT + 1, 'x', BadInput)
    assert stamp_seconds(1.7e9, 'stamp', BadInput) == 1.7e9
    for bad, match in ((1e300, 'below 2\\*\\*31 s'), (2.0**31, 'below'), (-1.0, '>= 0'),
                       (float('inf'), 'finite')):
        with pytest.raises(BadInput, match=match):
            stamp_seconds(bad, 'stamp', BadInput)
