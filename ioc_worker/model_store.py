"""The person-model store: one ``<person_id>.<side>.json`` per arm, never older over newer.

Records are ``person_model/2`` (:mod:`ioc_worker.person_model`), written atomically
(:mod:`reach_common.persistence`); a lock file per model makes compare-and-replace atomic
across processes, so two workers never replace a newer version by an older one. A
``person_model/1`` file ``<person_id>.json`` of an older store is loaded as that person's
right arm (``<person_id>.R``); a newer version under the new name wins over it.
"""

from __future__ import annotations

import fcntl
import json
import os
from pathlib import Path

from ioc_worker.errors import GprFitError, PersonModelError
from ioc_worker.person_model import (
    check_person_model_dict, MAX_JSON_BYTES, PersonModel, SCHEMA_V1,
)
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
    """Write ``<directory>/<key>.json`` atomically unless it holds a newer version.

    ``key`` is the model's :attr:`~ioc_worker.person_model.PersonModel.key`. A lock file
    per model (``.<key>.lock``) makes compare-and-replace atomic across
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
    path = folder / f'{model.key}.json'
    with open(folder / f'.{model.key}.lock', 'a', encoding='utf-8') as lock:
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
        By model key (``<person_id>.<side>``); of two records of one key (an old
        ``person_model/1`` file beside a new one), the higher version.
    problems : dict of str to str
        File name -> why it was skipped (unreadable, invalid, or its key does not match
        the file name).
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
            text = path.read_bytes()
            model = PersonModel.from_json(text)
            legacy = (json.loads(text).get('schema') == SCHEMA_V1
                      and model.person_id == path.stem)
            if model.key != path.stem and not legacy:
                raise PersonModelError(
                    f'expected the model {path.stem!r} (the file name), got person_id '
                    f'{model.person_id!r}, side {model.side!r}')
        except (OSError, UnicodeDecodeError, PersonModelError, GprFitError) as exc:
            problems[path.name] = str(exc)
            continue
        known = models.get(model.key)
        if known is None or known.version < model.version:
            models[model.key] = model
    return models, problems
