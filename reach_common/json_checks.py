"""Checks of decoded JSON data and of the arrays built from it, with messages a user can act on.

Every check raises the error class its caller passes as ``error`` (a :class:`ValueError`
subclass of the caller's package), with a message that states what was expected and what
was found, naming the offending key as a dotted path (``samples.t``, ``gpr.kernel``). JSON
types follow the decoded Python types: a bool is never a number, an int is an integer, a
float is a number.
"""

from __future__ import annotations

import json
import math
import re
from typing import Any, Callable, Mapping, Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

# Matched in full (``re.fullmatch``): ``$`` would let a trailing newline through.
ID_PATTERN = re.compile(r'[A-Za-z0-9_][A-Za-z0-9_.-]{0,63}')
# Largest integer a JSON reader in any language holds exactly (IEEE double): 2**53 - 1.
MAX_JSON_INT = 2**53 - 1
# Stamps fit ``builtin_interfaces/Time.sec`` (int32): [0, 2**31) s.
MAX_STAMP_S = float(2**31)
# Digits of the longest integer literal parsed (2**63 has 19); longer ones are refused
# before Python converts them (that costs quadratic time and raises past 4300 digits).
_MAX_INT_DIGITS = 20
_TYPE_NAMES = {str: 'string', int: 'integer', float: 'number', list: 'array', dict: 'object',
               type(None): 'null', bool: 'boolean'}

Kind = type | tuple[type, ...]


def load_json(text: str | bytes, max_bytes: int, error: type[ValueError],
              size_error: type[ValueError] | None = None) -> Any:
    """Parse UTF-8 JSON text of at most ``max_bytes`` bytes, strictly.

    Refused, with ``error``: other types than ``str``/``bytes``, invalid UTF-8 or JSON, the
    non-standard constants ``NaN``/``Infinity``, duplicate keys in an object, a nesting too
    deep for the parser, integer literals of more than 20 digits; with ``size_error``
    (default ``error``): more than ``max_bytes`` (checked before parsing).
    """
    size_error = size_error or error
    if isinstance(text, (bytes, bytearray)):
        if len(text) > max_bytes:
            raise size_error(f'expected a JSON text of at most {max_bytes} bytes, got '
                             f'{len(text)}')
        try:
            text = bytes(text).decode('utf-8')
        except UnicodeDecodeError as exc:
            raise error(f'expected UTF-8 JSON text, got: {exc}') from exc
    elif not isinstance(text, str):
        raise error(f'expected JSON text (str or bytes), got {type(text).__name__}')
    # Every character is at least one UTF-8 byte: long strings fail without encoding them.
    size = len(text) if len(text) > max_bytes else len(text.encode('utf-8', 'surrogatepass'))
    if size > max_bytes:
        raise size_error(f'expected a JSON text of at most {max_bytes} bytes, got {size}')

    def reject_constant(name: str) -> None:
        raise error(f'expected finite numbers, got the JSON constant {name}')

    def unique_keys(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
        data: dict[str, Any] = {}
        for key, value in pairs:
            if key in data:
                raise error(f'expected unique keys in every JSON object, got {key!r} twice')
            data[key] = value
        return data

    def bounded_int(literal: str) -> int:
        if len(literal.lstrip('-')) > _MAX_INT_DIGITS:
            raise error(f'expected integers of at most {_MAX_INT_DIGITS} digits, got one of '
                        f'{len(literal.lstrip("-"))}')
        return int(literal)

    try:
        return json.loads(text, parse_constant=reject_constant, object_pairs_hook=unique_keys,
                          parse_int=bounded_int)
    except json.JSONDecodeError as exc:
        raise error(f'expected valid JSON, got: {exc}') from exc
    except RecursionError:
        raise error('expected JSON of a sane nesting depth, got one too deep') from None


def json_type(value: Any) -> str:
    """Name the JSON type of a decoded value (``'number'``, ``'array'``, ...)."""
    if isinstance(value, bool):
        return 'boolean'
    if isinstance(value, (int, float)):
        return 'number'
    return _TYPE_NAMES.get(type(value), type(value).__name__)


def _kind_names(kind: Kind) -> str:
    """Name the JSON types of a Python type or tuple of types (int and float: number)."""
    kinds = kind if isinstance(kind, tuple) else (kind,)
    if int in kinds and float in kinds:
        kinds = tuple(k for k in kinds if k is not int)
    return ' or '.join(_TYPE_NAMES[k] for k in kinds)


def is_number(value: Any) -> bool:
    """Return True for a JSON number (int or float, not bool)."""
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def check_keys(data: Mapping[str, Any], keys: Sequence[str], where: str,
               error: type[ValueError], unknown_error: type[ValueError] | None = None) -> None:
    """Check an object has exactly ``keys``; name the missing, then the unknown ones.

    ``unknown_error`` (default ``error``) is raised for keys the schema does not define: a
    new key means a new schema version.
    """
    missing = [k for k in keys if k not in data]
    if missing:
        raise error(f'missing key(s) {[where + k for k in missing]}')
    unknown = sorted(set(data) - set(keys))
    if unknown:
        raise (unknown_error or error)(
            f'unknown key(s) {[where + k for k in unknown]}; expected only {list(keys)}')


def require(data: Mapping[str, Any], key: str, kind: Kind, where: str,
            error: type[ValueError]) -> Any:
    """Return ``data[key]`` if it is present and of the JSON type ``kind``."""
    if key not in data:
        raise error(f'missing key(s) {[where + key]}')
    value = data[key]
    kinds = kind if isinstance(kind, tuple) else (kind,)
    if isinstance(value, bool) or not isinstance(value, kinds):
        raise error(f'expected {where}{key} of JSON type {_kind_names(kind)}, got '
                    f'{json_type(value)}')
    return value


def number_list(values: list[Any], name: str, error: type[ValueError],
                length: int | None = None) -> list[Any]:
    """Check a JSON array holds numbers only (``length`` of them if given); return it."""
    if length is not None and len(values) != length:
        raise error(f'expected {name} as {length} numbers, got {len(values)}')
    for i, value in enumerate(values):
        if not is_number(value):
            raise error(f'expected {name}[{i}] of JSON type number, got {json_type(value)}')
    return values


def number_rows(values: list[Any], name: str, n_cols: int,
                error: type[ValueError]) -> list[list[Any]]:
    """Check a JSON array of arrays of ``n_cols`` numbers; return it."""
    for i, row in enumerate(values):
        if not isinstance(row, list) or len(row) != n_cols:
            shown = f'an array of {len(row)}' if isinstance(row, list) else json_type(row)
            raise error(f'expected {name}[{i}] as an array of {n_cols} numbers, got {shown}')
        number_list(row, f'{name}[{i}]', error)
    return values


def _numeric(value: Any) -> bool:
    """Return True if ``value`` converts to a numeric (not bool or string) array."""
    try:
        kind = np.asarray(value).dtype.kind
    except (ValueError, TypeError):
        return False
    return kind in 'iuf'


def check_finite(arr: NDArray[np.float64], name: str, error: type[ValueError]) -> None:
    """Raise ``error`` naming the first NaN or Inf of ``arr`` (``1e999`` decodes to Inf)."""
    if not np.all(np.isfinite(arr)):
        index = tuple(int(i) for i in np.argwhere(~np.isfinite(arr))[0])
        raise error(f'expected finite {name}, got {arr[index]} at index {index}')


def _read_only_finite(value: ArrayLike, name: str, error: type[ValueError],
                      fits: Callable[[NDArray[np.float64]], bool],
                      expected: str) -> NDArray[np.float64]:
    """Return ``value`` as a read-only finite float64 array if ``fits(array)``."""
    arr = np.array(value, dtype=np.float64) if _numeric(value) else None
    if arr is None or not fits(arr):
        shape = np.shape(value) if arr is not None else type(value).__name__
        raise error(f'expected {name} {expected}, got {shape}')
    check_finite(arr, name, error)
    arr.setflags(write=False)
    return arr


def finite_vector(value: ArrayLike, name: str, length: int | None,
                  error: type[ValueError]) -> NDArray[np.float64]:
    """Return a read-only finite float64 vector, shape (length,) (any length if None)."""
    return _read_only_finite(
        value, name, error, lambda a: a.ndim == 1 and length in (None, a.shape[0]),
        f'as {length or "n"} finite numbers')


def finite_matrix(value: ArrayLike, name: str, n_rows: int | None, n_cols: int,
                  error: type[ValueError]) -> NDArray[np.float64]:
    """Return a read-only finite float64 array, shape (n_rows, n_cols) (any rows if None)."""
    if n_rows is None and _numeric(value) and np.size(value) == 0:
        value = np.empty((0, n_cols))
    return _read_only_finite(
        value, name, error,
        lambda a: a.ndim == 2 and a.shape[1] == n_cols and n_rows in (None, a.shape[0]),
        f'of shape ({n_rows or "n"}, {n_cols})')


def finite_number(value: Any, name: str, error: type[ValueError],
                  low: float | None = None, low_open: bool = False) -> float:
    """Return a finite real number (bool refused) as float, ``>= low`` (``> low`` if open)."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, float, np.number)):
        raise error(f'expected {name} as a number, got {type(value).__name__}')
    number = float(value)
    if not math.isfinite(number):
        raise error(f'expected finite {name}, got {number!r}')
    if low is not None and (number < low or (low_open and number == low)):
        raise error(f'expected {name} {">" if low_open else ">="} {low:g}, got {number!r}')
    return number


def non_negative_int(value: Any, name: str, error: type[ValueError],
                     high: int = MAX_JSON_INT) -> int:
    """Return an integer in ``[0, high]`` as int (bool refused; ``high`` 2**53 - 1)."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):
        raise error(f'expected {name} as an integer, got {type(value).__name__}')
    if value < 0:
        raise error(f'expected {name} >= 0, got {value}')
    if value > high:
        raise error(f'expected {name} <= {high}, got {value}')
    return int(value)


def stamp_seconds(value: Any, name: str, error: type[ValueError]) -> float:
    """Return a stamp, s, as float: finite, in ``[0, 2**31)`` (``builtin_interfaces/Time``)."""
    number = finite_number(value, name, error, 0.0)
    if number >= MAX_STAMP_S:
        raise error(f'expected {name} below 2**31 s, got {number!r}')
    return number


def identifier(value: Any, name: str, error: type[ValueError]) -> str:
    """Return an id string: 1-64 characters ``[A-Za-z0-9_.-]``, no leading dot or dash.

    Ids name files (``<person_id>.json``), so a path such as ``../etc`` is refused.
    """
    if not isinstance(value, str) or not ID_PATTERN.fullmatch(value):
        raise error(f'expected {name} of 1-64 characters [A-Za-z0-9_.-] not starting with a '
                    f'dot or dash, got {value!r}')
    return value
