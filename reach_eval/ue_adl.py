"""Reader of the extracted UE_ADLdatabase reaching trials (joint trajectories as CSV).

One folder per subject (``ADL001`` ..), one ``<task><side><k>.csv`` per trial (task ``F``
forward or ``A`` across, side ``R``/``L`` the moving arm, k = 1..5) at 100 Hz, positions in
m in a REP-103 world frame (x forward, y left, z up), gaps ``nan``; plus ``subjects.csv``.

Pure code: numpy and the standard library only.
"""

from collections.abc import Iterable, Mapping
import csv
from dataclasses import dataclass
import math
import os
from pathlib import Path
import re
from types import MappingProxyType

import numpy as np
from numpy.typing import NDArray

from reach_eval.errors import DatasetError

# Overrides the dataset location.
ROOT_ENV_VAR = 'HRP_UE_ADL_ROOT'
UE_ADL_RATE_HZ = 100.0
TASKS = ('F', 'A')
SIDES = ('R', 'L')
TRIAL_HEADER = (
    't',
    'shoulder_x', 'shoulder_y', 'shoulder_z',
    'elbow_x', 'elbow_y', 'elbow_z',
    'wrist_x', 'wrist_y', 'wrist_z',
    'fingertip_x', 'fingertip_y', 'fingertip_z',
)

TRIALS_PER_SIDE = 5

_SUBJECT_RE = re.compile(r'^ADL\d{3}$')
_TRIAL_RE = re.compile(r'^(?P<task>[FA])(?P<side>[RL])(?P<k>[1-9][0-9]*)\.csv$')
# Sheet task names; only F and A trials were extracted, the others are dropped.
_TASK_LETTERS = {'forward': 'F', 'across': 'A', 'drink': 'D', 'comb': 'C'}
# Relative to parents[2] of this file.
_RELATIVE_ROOT = Path('shared') / 'datasets' / 'ue_adl'
# Max distance of t * rate_hz from an integer, frames (t is written with 5 decimals).
_GRID_TOLERANCE_FRAMES = 0.01


@dataclass(frozen=True, eq=False)
class Trial:
    """One reaching trial: joint positions of the moving arm over time.

    ``subject`` e.g. ``'ADL003'``, ``task`` 'F'/'A', ``side`` 'R'/'L', ``index`` k >= 1.

    Attributes
    ----------
    t_s : numpy.ndarray, shape (n,)
        Sample times in s, strictly increasing, 0 at the first exported frame.
    shoulder_m, elbow_m, wrist_m, fingertip_m : numpy.ndarray, shape (n, 3)
        Joint centre / fingertip positions in m (x forward, y left, z up); NaN where missing.

    """

    subject: str
    task: str
    side: str
    index: int
    t_s: NDArray[np.float64]
    shoulder_m: NDArray[np.float64]
    elbow_m: NDArray[np.float64]
    wrist_m: NDArray[np.float64]
    fingertip_m: NDArray[np.float64]
    rate_hz: float
    path: Path

    @property
    def name(self) -> str:
        """Trial name ``<task><side><k>``, e.g. ``'FR1'``."""
        return f'{self.task}{self.side}{self.index}'

    @property
    def n_samples(self) -> int:
        """Number of rows (frames) of the trial, missing ones included."""
        return int(self.t_s.shape[0])

    @property
    def valid_mask(self) -> NDArray[np.bool_]:
        """Rows whose shoulder, elbow and wrist are all finite, shape (n,) bool."""
        joints = np.concatenate([self.shoulder_m, self.elbow_m, self.wrist_m], axis=1)
        return np.all(np.isfinite(joints), axis=1)

    @property
    def frame_index(self) -> NDArray[np.int64]:
        """Frame number of each row on the ``rate_hz`` grid, ``rint(t_s * rate_hz)``, (n,)."""
        return np.rint(self.t_s * self.rate_hz).astype(np.int64)


@dataclass(frozen=True, eq=False)
class SubjectInfo:
    """One row of ``subjects.csv``: what the participant sheet says about a subject.

    Attributes
    ----------
    gender : str
        ``'F'`` or ``'M'``.
    mass_kg : float
        The sheet's ``Weight``.
    hand_to_start : str
        ``'R'`` or ``'L'``: the arm that performed each task first.
    task_order : tuple of str
        ``'F'``, ``'A'`` in the sheet's Task1..Task4 order (other tasks dropped).
    upper_arm_m, forearm_m : Mapping[str, float]
        Measured mean shoulder-elbow / elbow-wrist distance per side (``'R'``, ``'L'``).

    """

    subject: str
    age_years: int
    gender: str
    height_m: float
    mass_kg: float
    hand_to_start: str
    task_order: tuple[str, ...]
    upper_arm_m: Mapping[str, float]
    forearm_m: Mapping[str, float]


def default_dataset_root() -> Path:
    """Locate the extracted UE_ADL dataset folder.

    ``$HRP_UE_ADL_ROOT`` if set, else ``<repo>/../shared/datasets/ue_adl``. Raises
    :class:`DatasetError` if the folder does not exist.
    """
    env_value = os.environ.get(ROOT_ENV_VAR)
    if env_value:
        root = Path(env_value).expanduser()
        if not root.is_dir():
            msg = f'{ROOT_ENV_VAR}={env_value!r}: expected an existing dataset folder, not found'
            raise DatasetError(msg)
        return root
    candidates = (Path(__file__).resolve().parents[2] / _RELATIVE_ROOT,)
    for candidate in candidates:
        if candidate.is_dir():
            return candidate
    tried = ', '.join(str(c) for c in candidates)
    msg = (f'UE_ADL dataset not found: expected a folder at {tried}; '
           f'set {ROOT_ENV_VAR} to the dataset folder')
    raise DatasetError(msg)


def _resolve_root(root: Path | str | None) -> Path:
    if root is None:
        return default_dataset_root()
    root = Path(root)
    if not root.is_dir():
        msg = f'dataset root: expected an existing folder, got {str(root)!r}'
        raise DatasetError(msg)
    return root


def _parse_trial_name(path: Path) -> tuple[str, str, int]:
    match = _TRIAL_RE.match(path.name)
    if match is None:
        msg = (f'{path}: expected a trial file name <task><side><k>.csv with task F|A, '
               f'side R|L, k >= 1 (e.g. FR1.csv), got {path.name!r}')
        raise DatasetError(msg)
    return match['task'], match['side'], int(match['k'])


def _parse_values(path: Path, rows: list[list[str]]) -> NDArray[np.float64]:
    """Convert string rows to a float array, naming the first offending cell on failure."""
    try:
        return np.asarray(rows, dtype=np.float64)
    except ValueError:
        pass
    for line_index, row in enumerate(rows):
        for column, cell in zip(TRIAL_HEADER, row):
            try:
                float(cell)
            except ValueError as err:
                msg = (f'{path}, line {line_index + 2}, column {column!r}: expected a number '
                       f'or nan, got {cell!r}')
                raise DatasetError(msg) from err
    msg = f'{path}: expected numeric values, could not convert the rows'
    raise DatasetError(msg)


def load_trial(path: Path | str, rate_hz: float = UE_ADL_RATE_HZ) -> Trial:
    """Read one trial CSV file.

    ``path`` is ``<root>/<subject>/<task><side><k>.csv`` (the trial's identity comes from
    it); ``t`` must lie on the ``rate_hz`` frame grid. Non-finite positions become NaN.

    Raises
    ------
    DatasetError
        Unreadable file, wrong file name or header, a row with the wrong column count, a
        non-numeric value, no data rows, a non-finite, non-increasing or off-grid ``t``.

    """
    path = Path(path)
    task, side, index = _parse_trial_name(path)
    if not rate_hz > 0.0 or not math.isfinite(rate_hz):
        msg = f'rate_hz: expected a finite positive rate, got {rate_hz!r}'
        raise DatasetError(msg)
    try:
        with path.open(newline='', encoding='utf-8') as stream:
            lines = list(csv.reader(stream))
    except (OSError, UnicodeDecodeError, csv.Error) as err:
        msg = f'{path}: expected a readable UTF-8 CSV file ({err})'
        raise DatasetError(msg) from err
    if not lines:
        msg = f'{path}: expected the header {",".join(TRIAL_HEADER)!r}, got an empty file'
        raise DatasetError(msg)
    header = tuple(cell.strip() for cell in lines[0])
    if header != TRIAL_HEADER:
        msg = f'{path}: expected the header {",".join(TRIAL_HEADER)!r}, got {",".join(header)!r}'
        raise DatasetError(msg)
    rows = [row for row in lines[1:] if row]
    for line_index, row in enumerate(lines[1:]):
        if row and len(row) != len(TRIAL_HEADER):
            msg = (f'{path}, line {line_index + 2}: expected {len(TRIAL_HEADER)} columns, '
                   f'got {len(row)}')
            raise DatasetError(msg)
    if not rows:
        msg = f'{path}: expected at least one data row, got none'
        raise DatasetError(msg)
    values = _parse_values(path, rows)
    t_s = values[:, 0].copy()
    if not np.all(np.isfinite(t_s)):
        bad = int(np.flatnonzero(~np.isfinite(t_s))[0])
        msg = f'{path}: expected a finite t in every row, got {t_s[bad]!r} in data row {bad + 1}'
        raise DatasetError(msg)
    steps = np.diff(t_s)
    if np.any(steps <= 0.0):
        bad = int(np.flatnonzero(steps <= 0.0)[0])
        msg = (f'{path}: expected strictly increasing t, got t = {t_s[bad]!r} then '
               f'{t_s[bad + 1]!r} (data rows {bad + 1}, {bad + 2})')
        raise DatasetError(msg)
    frames = t_s * rate_hz
    off_grid = np.abs(frames - np.rint(frames)) > _GRID_TOLERANCE_FRAMES
    if np.any(off_grid):
        bad = int(np.flatnonzero(off_grid)[0])
        msg = (f'{path}: expected t on the {rate_hz:g} Hz frame grid (a multiple of '
               f'{1.0 / rate_hz:g} s), got t = {t_s[bad]!r} in data row {bad + 1}')
        raise DatasetError(msg)
    joints = values[:, 1:].reshape(-1, 4, 3)
    joints = np.where(np.isfinite(joints), joints, np.nan)
    return Trial(
        subject=path.parent.name,
        task=task,
        side=side,
        index=index,
        t_s=t_s,
        shoulder_m=np.ascontiguousarray(joints[:, 0, :]),
        elbow_m=np.ascontiguousarray(joints[:, 1, :]),
        wrist_m=np.ascontiguousarray(joints[:, 2, :]),
        fingertip_m=np.ascontiguousarray(joints[:, 3, :]),
        rate_hz=float(rate_hz),
        path=path,
    )


def _cell(path: Path, row: Mapping[str, str], names: tuple[str, ...]) -> str:
    for name in names:
        if name in row and row[name] is not None:
            return row[name].strip()
    msg = f'{path}: expected a column {" or ".join(repr(n) for n in names)}, not found'
    raise DatasetError(msg)


def _number(path: Path, subject: str, row: Mapping[str, str], names: tuple[str, ...]) -> float:
    text = _cell(path, row, names)
    try:
        value = float(text)
    except ValueError as err:
        msg = f'{path}, {subject}, column {names[0]!r}: expected a number, got {text!r}'
        raise DatasetError(msg) from err
    if not math.isfinite(value):
        msg = f'{path}, {subject}, column {names[0]!r}: expected a finite number, got {text!r}'
        raise DatasetError(msg)
    return value


def _side_letter(path: Path, subject: str, text: str) -> str:
    letter = text.strip().upper()
    if letter not in SIDES:
        msg = f'{path}, {subject}, column "HandtoStart": expected R or L, got {text!r}'
        raise DatasetError(msg)
    return letter


def _task_order(path: Path, subject: str, row: Mapping[str, str]) -> tuple[str, ...]:
    order: list[str] = []
    for column in ('Task1', 'Task2', 'Task3', 'Task4'):
        text = _cell(path, row, (column,))
        letter = _TASK_LETTERS.get(text.lower())
        if letter is None:
            known = ', '.join(name.capitalize() for name in _TASK_LETTERS)
            msg = f'{path}, {subject}, column {column!r}: expected one of {known}, got {text!r}'
            raise DatasetError(msg)
        if letter in TASKS and letter not in order:
            order.append(letter)
    return tuple(order)


def load_subjects(root: Path | str | None = None) -> dict[str, SubjectInfo]:
    """Read the participant sheet ``subjects.csv``; return {subject id: info} in row order.

    ``root`` defaults to :func:`default_dataset_root` (here and below). Raises
    :class:`DatasetError` on a missing file or column, a malformed value or a duplicate.
    """
    path = _resolve_root(root) / 'subjects.csv'
    try:
        with path.open(newline='', encoding='utf-8') as stream:
            reader = csv.DictReader(stream)
            if reader.fieldnames is not None:
                reader.fieldnames = [name.strip() for name in reader.fieldnames]
            rows = list(reader)
    except (OSError, UnicodeDecodeError, csv.Error) as err:
        msg = f'{path}: expected a readable UTF-8 CSV participant sheet ({err})'
        raise DatasetError(msg) from err
    subjects: dict[str, SubjectInfo] = {}
    for row in rows:
        subject = _cell(path, row, ('Participant',))
        if not _SUBJECT_RE.match(subject):
            msg = f'{path}, column "Participant": expected an id like ADL001, got {subject!r}'
            raise DatasetError(msg)
        if subject in subjects:
            msg = f'{path}: expected one row per subject, got {subject} twice'
            raise DatasetError(msg)
        age = _number(path, subject, row, ('Age',))
        upper_arm = {side: _number(path, subject, row, (f'measured_{side}UA_m',))
                     for side in SIDES}
        forearm = {side: _number(path, subject, row, (f'measured_{side}LA_m',))
                   for side in SIDES}
        subjects[subject] = SubjectInfo(
            subject=subject,
            age_years=int(age),
            gender=_cell(path, row, ('Gender',)),
            height_m=_number(path, subject, row, ('Height', 'Height [m]')),
            mass_kg=_number(path, subject, row, ('Weight', 'Weight [kg]')),
            hand_to_start=_side_letter(path, subject, _cell(path, row, ('HandtoStart',))),
            task_order=_task_order(path, subject, row),
            upper_arm_m=MappingProxyType(upper_arm),
            forearm_m=MappingProxyType(forearm),
        )
    if not subjects:
        msg = f'{path}: expected at least one subject row, got none'
        raise DatasetError(msg)
    return subjects


def _check_choices(label: str, values: Iterable[str] | None,
                   allowed: tuple[str, ...]) -> frozenset[str] | None:
    if values is None:
        return None
    chosen = frozenset(values)
    unknown = sorted(chosen.difference(allowed))
    if unknown:
        msg = f'{label}: expected values among {", ".join(allowed)}, got {", ".join(unknown)}'
        raise DatasetError(msg)
    return chosen


def list_trials(root: Path | str | None = None, subjects: Iterable[str] | None = None,
                tasks: Iterable[str] | None = None,
                sides: Iterable[str] | None = None) -> list[Path]:
    """List trial files, optionally filtered.

    ``subjects`` default to all ``ADLnnn`` folders, ``tasks`` and ``sides`` to all. Returns
    sorted trial paths. Raises :class:`DatasetError` on an unknown task or side letter, or a
    requested subject without a folder.
    """
    root = _resolve_root(root)
    task_set = _check_choices('tasks', tasks, TASKS)
    side_set = _check_choices('sides', sides, SIDES)
    if subjects is None:
        folders = [p for p in root.iterdir() if p.is_dir() and _SUBJECT_RE.match(p.name)]
    else:
        folders = []
        for subject in subjects:
            folder = root / subject
            if not _SUBJECT_RE.match(subject) or not folder.is_dir():
                msg = f'subject {subject!r}: expected a folder {folder}, not found'
                raise DatasetError(msg)
            folders.append(folder)
    paths: list[Path] = []
    for folder in folders:
        for path in folder.iterdir():
            match = _TRIAL_RE.match(path.name)
            if match is None or not path.is_file():
                continue
            if task_set is not None and match['task'] not in task_set:
                continue
            if side_set is not None and match['side'] not in side_set:
                continue
            paths.append(path)
    return sorted(set(paths))


def recorded_order(info: SubjectInfo) -> list[str]:
    """Trial names of a subject in the order in which they were (presumably) recorded.

    Assumed from the sheet (the dataset has no times between trials): tasks in Task1..Task4
    order, per task ``HandtoStart``'s side first, per side k = 1..5. Returns names like
    ``['FR1', ..., 'FR5', 'FL1', ..., 'AL5']``.
    """
    other = 'L' if info.hand_to_start == 'R' else 'R'
    return [f'{task}{side}{k}'
            for task in info.task_order
            for side in (info.hand_to_start, other)
            for k in range(1, TRIALS_PER_SIDE + 1)]


def load_person(subject: str, root: Path | str | None = None, *,
                tasks: Iterable[str] | None = None,
                sides: Iterable[str] | None = None) -> list[Trial]:
    """Load all trials of one subject in recorded order (see :func:`recorded_order`).

    Absent files are skipped; ``tasks``, ``sides`` filter as in :func:`list_trials`.

    Raises
    ------
    DatasetError
        Subject not in ``subjects.csv`` or without a folder, no matching trial file, a trial
        file outside the recorded order (e.g. a task the sheet does not list), or a bad file.

    """
    root = _resolve_root(root)
    infos = load_subjects(root)
    if subject not in infos:
        msg = f'subject {subject!r}: expected one of {", ".join(infos)} (subjects.csv)'
        raise DatasetError(msg)
    order = recorded_order(infos[subject])
    paths = {p.stem: p for p in list_trials(root, [subject], tasks, sides)}
    unplaced = sorted(set(paths).difference(order))
    if unplaced:
        listed = ', '.join(infos[subject].task_order)
        msg = (f'{subject}: expected only trials of the tasks listed in subjects.csv '
               f'({listed}), got files outside that order: {", ".join(unplaced)}')
        raise DatasetError(msg)
    if not paths:
        msg = f'{subject}: expected at least one matching trial file in {root / subject}, got none'
        raise DatasetError(msg)
    return [load_trial(paths[name]) for name in order if name in paths]
