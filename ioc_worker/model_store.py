"""The person-model store: one ``<person_id>.json`` per person, never older over newer.

Records are ``person_model/1`` (:mod:`ioc_worker.person_model`), written atomically
(:mod:`reach_common.persistence`); a lock file per person makes compare-and-replace atomic
across processes, so two workers never replace a newer version by an older one.
"""

from __future__ import annotations

import fcntl
import json
import os
from pathlib import Path

from ioc_worker.errors import GprFitError, PersonModelError
from ioc_worker.person_model import check_person_model_dict, MAX_JSON_BYTES, PersonModel
from reach_common.persistence import atomic_write_text


def _stored_version(path: Path) -> int | None:
    """Return the version stored in ``path``, or None if it is missing or unreadable."""
    try:
        if path.stat().st_size > MAX_JSON_BYTES:
            return None
        data = json.loads(path.read_text(encoding='utf-8'))
    except (OSError, ValueError, UnicodeDecodeError):
        return None
    version = data.get('version') if isinstance(data, dict) else None
    return version if isinstance(version, int) and not isinstance(version, bool) else None


def save_person_model(directory: str | os.PathLike, model: PersonModel) -> bool:
    """Write ``<directory>/<person_id>.json`` atomically unless it holds a newer version.

    A lock file per person (``.<person_id>.lock``) makes compare-and-replace atomic across
    processes. A corrupt existing file is replaced.

    Parameters
    ----------
    directory : path-like
        Model store folder (created if missing).
    model : PersonModel
        Model to store.

    Returns
    -------
    bool
        True if written; False if the stored version is the same or newer (kept).
    """
    text = model.to_json()
    check_person_model_dict(json.loads(text))
    folder = Path(directory)
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f'{model.person_id}.json'
    with open(folder / f'.{model.person_id}.lock', 'a', encoding='utf-8') as lock:
        fcntl.flock(lock.fileno(), fcntl.LOCK_EX)
        stored = _stored_version(path)
        if stored is not None and stored >= model.version:
            return False
        atomic_write_text(path, text)
    return True


def load_person_models(
        directory: str | os.PathLike) -> tuple[dict[str, PersonModel], dict[str, str]]:
    """Load every ``*.json`` person model of a folder, skipping bad files.

    Parameters
    ----------
    directory : path-like
        Model store folder; a missing folder holds no models.

    Returns
    -------
    models : dict of str to PersonModel
        By person id.
    problems : dict of str to str
        File name -> why it was skipped (unreadable, invalid, or its person_id does not
        match the file name).
    """
    folder = Path(directory)
    models: dict[str, PersonModel] = {}
    problems: dict[str, str] = {}
    if not folder.is_dir():
        return models, problems
    for path in sorted(folder.glob('*.json')):
        try:
            if path.stat().st_size > MAX_JSON_BYTES:
                raise PersonModelError(
                    f'expected at most {MAX_JSON_BYTES} bytes, got {path.stat().st_size}')
            model = PersonModel.from_json(path.read_bytes())
            if model.person_id != path.stem:
                raise PersonModelError(
                    f'expected person_id {path.stem!r} (the file name), got '
                    f'{model.person_id!r}')
        except (OSError, UnicodeDecodeError, PersonModelError, GprFitError) as exc:
            problems[path.name] = str(exc)
            continue
        models[model.person_id] = model
    return models, problems
