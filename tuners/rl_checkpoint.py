"""Checkpoints of ``piezo-lab train`` (``--checkpoint-every``, ``--resume``): the files, their atomic
writes, the newest complete one, and the settings a resume must share.

A checkpoint after N env steps (summed over the envs) in a folder D is

* ``D/ckpt_<N>_steps.zip``: the SB3 model (``model.save``: the policy's and the optimiser's state,
  the step and update counters). It contains cloudpickle data, as every SB3 zip: resume only
  checkpoints you wrote yourself;
* ``D/ckpt_<N>_steps_replay.npz`` (SAC only): the filled part of the replay buffer as plain arrays
  (``numpy.load`` without pickle). Only the newest checkpoint keeps its buffer (a full SAC buffer
  is ~280 MB); an older SAC checkpoint cannot be resumed;
* ``D/ckpt_<N>_steps.json``: the manifest, written last: :data:`FORMAT`, N, the training settings
  (:func:`training_settings`), the SHA-256 of each part, the progress history, the training wall
  time and the TensorBoard run so far.

Each file is written to a hidden temporary file in D (``.tmp-*``), flushed to the disk and renamed
into place (``os.replace``, atomic on POSIX), the manifest last. A checkpoint exists once its
manifest does, and a part whose hash differs from the manifest's (a write cut short by a full disk,
an edit) makes it invalid: :func:`resolve` skips it and takes the newest valid one. A run killed
while it writes leaves at most a ``.tmp-*`` file, which nothing reads.

The training has no normalisation state (no ``VecNormalize``): the reward scale and the action map
(``tuners.rl.ActionMap``) are deterministic functions of the settings and are rebuilt on resume.

Light at import (json, hashlib, numpy): no torch or SB3.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
from pathlib import Path

import numpy as np

from .errors import RLError

#: the manifest's ``format`` key
FORMAT = "piezo-lab-rl-checkpoint/1"
#: the best model of the held-out evaluation (``--eval-every``), beside the checkpoints
BEST_MODEL, BEST_INFO = "best_model.zip", "best_model.json"

_MANIFEST = re.compile(r"^ckpt_(\d+)_steps\.json$")
_PART = re.compile(r"^ckpt_(\d+)_steps(_replay\.npz|\.zip|\.json)$")

#: the settings a resume must share with its checkpoint (everything that defines the learning
#: problem and the network), with the options of ``piezo-lab train`` that set them
SETTINGS_OPTIONS = {
    "algo": "--algo",
    "env_id": "--env",
    "n_envs": "--n-envs",
    "seed": "--seed",
    "env_kwargs": "the env (--action-gains, --gain-range, --ki-gamma's ki range, --amplitude, --frequency-range, "
                  "--stair-prob, --reward-weight, --params)",
    "action_map": "the action space (--prior, --residual-scale, --residual-map, --ki-gamma, --squash, --min-margin, "
                  "--margin-penalty, --margin-slack)",
    "policy_kwargs": "the network (--net-arch, --log-std-init)",
    "algo_kwargs": "the algorithm's options (--learning-rate, --batch-size, --gamma, --n-steps, --n-epochs, "
                   "--gradient-steps, --learning-starts, --target-entropy)",
    "reward_scale": "--reward-scale",
}


class CheckpointError(RLError):
    """A checkpoint that cannot be read or resumed; the message names the file and what to do."""


def canonical(x):
    """``x`` as JSON would give it back (tuples as lists, sorted keys): settings compare equal or not
    whatever container types the caller used."""
    return json.loads(json.dumps(x, sort_keys=True))


def training_settings(algo: str, seed: int, n_envs: int, env_id: str, env_kwargs: dict | None,
                      algo_kwargs: dict | None, reward_scale: float, action_map: dict | None,
                      policy_kwargs: dict | None) -> dict:
    """The settings of :data:`SETTINGS_OPTIONS` as plain JSON. ``algo_kwargs`` are the options the
    caller gave (not SB3's defaults filled in, some of which depend on ``timesteps``: a resume may
    raise ``timesteps``).

    :raises CheckpointError: a setting is not JSON (e.g. twin parameters given as an object rather
        than a file path).
    """
    raw = {"algo": algo, "seed": int(seed), "n_envs": int(n_envs), "env_id": env_id, "env_kwargs": dict(env_kwargs or {}),
           "algo_kwargs": dict(algo_kwargs or {}), "reward_scale": float(reward_scale),
           "action_map": dict(action_map or {}), "policy_kwargs": dict(policy_kwargs or {})}
    try:
        return canonical(raw)
    except (TypeError, ValueError) as e:
        raise CheckpointError(f"checkpoints need settings that are plain JSON (twin parameters as a file path): {e}") from None


def _short(v, limit: int = 120) -> str:
    s = json.dumps(v, sort_keys=True)
    return s if len(s) <= limit else s[:limit - 3] + "..."


def settings_differences(saved: dict, now: dict) -> list[str]:
    """``"key: checkpoint X, this run Y"`` for each setting of :data:`SETTINGS_OPTIONS` that differs
    (nested dicts key by key, e.g. ``env_kwargs.action_gains``)."""
    out = []

    def walk(prefix, a, b):
        if isinstance(a, dict) and isinstance(b, dict):
            for k in sorted(set(a) | set(b)):
                walk(f"{prefix}.{k}", a.get(k), b.get(k))
        elif a != b:
            out.append(f"{prefix}: checkpoint {_short(a)}, this run {_short(b)}")

    saved, now = canonical(saved), canonical(now)
    for key in SETTINGS_OPTIONS:
        before = len(out)
        walk(key, saved.get(key), now.get(key))
        if len(out) > before:
            out[before] += f" ({SETTINGS_OPTIONS[key]})"
    return out


def check_resumable(manifest: dict, settings: dict) -> None:
    """Refuse (:class:`CheckpointError`) a resume whose settings differ from its checkpoint's."""
    diff = settings_differences(manifest.get("settings") or {}, settings)
    if diff:
        raise CheckpointError(
            f"cannot resume {manifest['path']} ({manifest['timesteps']} steps): it was trained with other settings; "
            + "; ".join(diff) + ". Resume with the command that wrote it (only --timesteps may change), "
            "or train afresh without --resume")


# --------------------------------------------------------------------------- files
def sha256(path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _fsync(path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _tmp(folder: Path, name: str) -> Path:
    """A hidden temporary name in ``folder`` that keeps ``name``'s suffix (SB3 appends .zip otherwise)."""
    return folder / f".tmp-{os.getpid()}-{name}"


def write_atomic(path, write) -> Path:
    """``write(tmp_path)`` into a hidden temporary file beside ``path``, flushed to the disk, then
    renamed onto ``path`` (atomic: ``path`` is either the old file or the complete new one)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _tmp(path.parent, path.name)
    try:
        write(tmp)
        _fsync(tmp)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path


def write_json_atomic(path, obj) -> Path:
    return write_atomic(path, lambda p: Path(p).write_text(json.dumps(obj, indent=1) + "\n"))


def name(steps: int) -> str:
    """The stem of the checkpoint after ``steps`` env steps."""
    return f"ckpt_{int(steps)}_steps"


def save_replay_buffer(buffer, path) -> None:
    """The filled part of an SB3 ``ReplayBuffer`` as plain arrays (``np.savez``, no pickle)."""
    upto = buffer.buffer_size if buffer.full else buffer.pos
    arrays = {k: getattr(buffer, k)[:upto] for k in ("observations", "next_observations", "actions", "rewards",
                                                     "dones", "timeouts") if getattr(buffer, k, None) is not None}
    with open(path, "wb") as f:
        np.savez(f, pos=np.int64(buffer.pos), full=np.bool_(buffer.full), buffer_size=np.int64(buffer.buffer_size),
                 **arrays)


def load_replay_buffer(buffer, path) -> int:
    """Fill an SB3 ``ReplayBuffer`` (of the same size and spaces) from :func:`save_replay_buffer`'s file;
    returns the number of transitions per env restored."""
    with np.load(path, allow_pickle=False) as z:
        if int(z["buffer_size"]) != buffer.buffer_size:
            raise CheckpointError(f"{path}: a replay buffer of {int(z['buffer_size'])} transitions per env, "
                                  f"the model's holds {buffer.buffer_size}")
        n = 0
        for k in ("observations", "next_observations", "actions", "rewards", "dones", "timeouts"):
            dst = getattr(buffer, k, None)
            if dst is None or k not in z.files:
                continue
            src = z[k]
            if src.shape[1:] != dst.shape[1:]:
                raise CheckpointError(f"{path}: {k} of shape {src.shape[1:]}, the model's buffer {dst.shape[1:]}")
            dst[:len(src)] = src
            n = len(src)
        buffer.pos, buffer.full = int(z["pos"]), bool(z["full"])
    return n


def write_checkpoint(model, folder, manifest: dict) -> Path:
    """Save ``model`` as the checkpoint of its ``num_timesteps`` in ``folder`` (see the module
    docstring); ``manifest`` holds the other fields (settings, history, ...). Returns the zip's path.
    The replay buffers of older checkpoints are removed once this one is complete."""
    folder = Path(folder)
    steps = int(model.num_timesteps)
    stem = name(steps)
    zip_path = write_atomic(folder / f"{stem}.zip", lambda p: model.save(str(p)))
    parts = {"model": {"file": zip_path.name, "sha256": sha256(zip_path)}}
    buf = getattr(model, "replay_buffer", None)
    if buf is not None:
        rb = write_atomic(folder / f"{stem}_replay.npz", lambda p: save_replay_buffer(buf, p))
        parts["replay_buffer"] = {"file": rb.name, "sha256": sha256(rb)}
    doc = {"format": FORMAT, "timesteps": steps, **manifest, "parts": parts}
    write_json_atomic(folder / f"{stem}.json", doc)
    for p in folder.glob("ckpt_*_steps_replay.npz"):
        m = _PART.match(p.name)
        if m and int(m.group(1)) != steps:
            p.unlink(missing_ok=True)
    return zip_path


def list_checkpoints(folder) -> list[tuple[int, Path]]:
    """(steps, manifest path) of every manifest in ``folder``, oldest first (not checked)."""
    folder = Path(folder)
    if not folder.is_dir():
        return []
    out = [(int(m.group(1)), p) for p in folder.iterdir() if (m := _MANIFEST.match(p.name))]
    return sorted(out)


def read_checkpoint(manifest_path, need_replay: bool | None = None) -> dict:
    """The manifest at ``manifest_path``, checked: its format, and each part present with its hash.
    Adds ``path`` (the model zip) and ``manifest_path``. ``need_replay``: also require the replay
    buffer (SAC) or not (None: as the manifest lists it)."""
    mp = Path(manifest_path)
    try:
        doc = json.loads(mp.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise CheckpointError(f"{mp}: not a readable checkpoint manifest ({type(e).__name__}: {e})") from None
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise CheckpointError(f"{mp}: not a checkpoint of piezo-lab train (format {FORMAT!r} expected)")
    steps, parts, settings = doc.get("timesteps"), doc.get("parts"), doc.get("settings")
    if not (isinstance(steps, int) and not isinstance(steps, bool) and steps >= 0 and isinstance(settings, dict)
            and isinstance(parts, dict) and isinstance(parts.get("model"), dict)):
        raise CheckpointError(f"{mp}: a malformed manifest (timesteps, settings or parts)")
    stem = name(steps)
    expected = {"model": f"{stem}.zip", "replay_buffer": f"{stem}_replay.npz"}
    for key, part in parts.items():   # only this checkpoint's own files, beside the manifest
        if key not in expected or not isinstance(part, dict) or part.get("file") != expected[key]:
            raise CheckpointError(f"{mp}: part {key!r} is not this checkpoint's file {expected.get(key, '?')}")
    if need_replay is None:
        need_replay = settings.get("algo") == "sac"
    for key, part in parts.items():
        p = mp.parent / part["file"]
        if not p.is_file():
            if key == "replay_buffer" and need_replay:
                raise CheckpointError(f"{mp}: its SAC replay buffer {p.name} is gone (only the newest checkpoint "
                                      "keeps one); resume from the newest checkpoint")
            if key == "model":
                raise CheckpointError(f"{mp}: its model {p.name} is missing")
            continue
        if sha256(p) != part.get("sha256"):
            raise CheckpointError(f"{p}: its contents differ from the manifest's hash (a partial or edited file)")
    if need_replay and "replay_buffer" not in parts:
        raise CheckpointError(f"{mp}: no replay buffer in this SAC checkpoint")
    doc["path"] = str(mp.parent / parts["model"]["file"])
    doc["manifest_path"] = str(mp)
    doc["replay_path"] = (str(mp.parent / parts["replay_buffer"]["file"]) if "replay_buffer" in parts else None)
    return doc


def resolve(path) -> tuple[dict, list[str]]:
    """The checkpoint that ``--resume PATH`` names: a checkpoint's ``.zip`` or ``.json``, or a folder
    (its newest valid checkpoint). Returns (manifest, notes on the newer checkpoints it skipped as
    invalid)."""
    p = Path(path)
    if not p.exists():
        raise CheckpointError(f"--resume {p}: no such file or folder")
    if p.is_dir():
        found = list_checkpoints(p)
        notes = []
        for steps, mp in reversed(found):
            try:
                return read_checkpoint(mp), notes
            except CheckpointError as e:
                notes.append(f"skipped {mp.name}: {e}")
        why = f" ({'; '.join(notes)})" if notes else ""
        raise CheckpointError(f"--resume {p}: no complete checkpoint in this folder{why}")
    m = _PART.match(p.name)
    if m is None:
        raise CheckpointError(f"--resume {p}: not a checkpoint of piezo-lab train (ckpt_<N>_steps.zip or .json, "
                              "or their folder)")
    mp = p.parent / f"{name(int(m.group(1)))}.json"
    if not mp.is_file():
        raise CheckpointError(f"--resume {p}: its manifest {mp.name} is missing (the checkpoint was not completed)")
    return read_checkpoint(mp), []


def our_files(folder) -> list[Path]:
    """The files of checkpoints and of the best model in ``folder`` (what a fresh run replaces)."""
    folder = Path(folder)
    if not folder.is_dir():
        return []
    return sorted(p for p in folder.iterdir() if p.is_file() and (_PART.match(p.name) or p.name in (BEST_MODEL, BEST_INFO)))


def remove_temporaries(folder) -> int:
    """Remove the ``.tmp-*`` files of writes that a killed run did not finish; returns how many."""
    folder = Path(folder)
    tmps = [p for p in folder.glob(".tmp-*") if p.is_file()] if folder.is_dir() else []
    for p in tmps:
        p.unlink(missing_ok=True)
    return len(tmps)


def newer_than(folder, steps: int) -> list[Path]:
    """The parts of checkpoints in ``folder`` after ``steps`` env steps."""
    return [p for p in our_files(folder) if (m := _PART.match(p.name)) and int(m.group(1)) > steps]


def read_best(folder) -> dict | None:
    """The held-out evaluation of ``best_model.zip`` in ``folder`` (``best_model.json``), if both are there
    and agree; else None."""
    folder = Path(folder)
    info, model = folder / BEST_INFO, folder / BEST_MODEL
    if not (info.is_file() and model.is_file()):
        return None
    try:
        doc = json.loads(info.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return None
    if not isinstance(doc, dict) or doc.get("sha256") != sha256(model):
        return None
    return doc


def write_best(model, folder, info: dict) -> Path:
    """``best_model.zip`` (atomic) and its ``best_model.json`` (the evaluation and the zip's hash)."""
    folder = Path(folder)
    p = write_atomic(folder / BEST_MODEL, lambda t: model.save(str(t)))
    write_json_atomic(folder / BEST_INFO, {**info, "sha256": sha256(p)})
    return p
