"""Readers and writers for retargeted G1 motion files.

* CSV (Unitree / LAFAN1 retarget, g1-moves; :func:`read_csv` / :func:`write_csv`): no header,
  36 columns: root xyz, quaternion **xyzw**, 29 joints.
* NPZ (BeyondMimic / holosoma; :func:`read_npz` / :func:`write_npz`): ``fps``, ``joint_pos [T, 36]``
  = MuJoCo qpos (quaternion wxyz), optional ``joint_names``.
* PKL (GMR; :func:`read_pkl` / :func:`write_pkl`): dict ``fps``, ``root_pos [T, 3]``,
  ``root_rot [T, 4]`` xyzw, ``dof_pos [T, 29]``.

Pickles are read with a restricted unpickler that only rebuilds numpy arrays and plain containers.
Every error names the file and, where it applies, the row or key.
"""

from __future__ import annotations

import io
import pickle
import zipfile
from pathlib import Path
from typing import ClassVar

import numpy as np

from physiflow.motion.clip import QUAT_NORM_TOLERANCE, MotionClip, check_fps
from physiflow.robot.g1 import G1_JOINT_NAMES

CSV_COLUMNS = 36


def _xyzw_to_wxyz(q: np.ndarray) -> np.ndarray:
    return q[:, [3, 0, 1, 2]]


def _wxyz_to_xyzw(q: np.ndarray) -> np.ndarray:
    return q[:, [1, 2, 3, 0]]


def _parse_csv_rows(path: Path) -> np.ndarray:
    """The rows of a CSV clip; errors name the file's line and column (1-based, as an editor shows them)."""
    try:
        text = path.read_text()
    except UnicodeDecodeError:
        raise ValueError(f"{path}: not a text CSV file (it does not decode as UTF-8)") from None
    rows, lines = [], []
    for number, line in enumerate(text.splitlines(), start=1):
        if not line.strip():
            continue
        cells = line.split(",")
        if len(cells) != CSV_COLUMNS:
            raise ValueError(f"{path}: line {number} has {len(cells)} columns, expected {CSV_COLUMNS} "
                             "(root xyz, quaternion xyzw, 29 joints)")
        try:
            rows.append([float(c) for c in cells])
        except ValueError:
            raise ValueError(f"{path}: line {number} has a value that is not a number: {line[:80]!r}") from None
        lines.append(number)
    if not rows:
        raise ValueError(f"{path}: no motion frames")
    data = np.array(rows)
    _check_csv_values(data, np.array(lines), path)
    return data


def _check_csv_values(data: np.ndarray, lines: np.ndarray, path: Path) -> None:
    bad = ~np.isfinite(data)
    if bad.any():
        row, column = np.argwhere(bad)[0]
        raise ValueError(f"{path}: line {lines[row]}, column {column + 1} holds {data[row, column]} "
                         "(every value must be finite)")
    norms = np.linalg.norm(data[:, 3:7], axis=1)
    off = np.abs(norms - 1.0) > QUAT_NORM_TOLERANCE
    if off.any():
        row = int(np.argmax(off))
        raise ValueError(f"{path}: line {lines[row]}: the quaternion in columns 4-7 (xyzw) has norm "
                         f"{norms[row]:.4f}, not a unit quaternion")


def read_csv(path: str | Path, *, fps: float) -> MotionClip:
    """Read a CSV clip (no header; root xyz, quaternion xyzw, 29 joints per row) sampled at ``fps``."""
    path = Path(path)
    fps = check_fps(fps, str(path))
    data = _parse_csv_rows(path)
    return MotionClip(fps, data[:, :3], _xyzw_to_wxyz(data[:, 3:7]), data[:, 7:], name=path.stem, source=str(path))


def write_csv(clip: MotionClip, path: str | Path) -> Path:
    """Write ``clip`` in the CSV layout of :func:`read_csv` (the fps is not stored: keep it with the data)."""
    path = Path(path)
    data = np.concatenate([clip.root_pos, _wxyz_to_xyzw(clip.root_quat), clip.joint_pos], axis=1)
    np.savetxt(path, data, delimiter=",", fmt="%.9g")
    return path


def _required(archive, key: str, path: Path):
    if key not in archive:
        raise ValueError(f"{path}: missing key {key!r}")
    return archive[key]


def _check_joint_names(names, path: Path) -> None:
    names = [str(n) for n in np.asarray(names).tolist()]
    unknown = [n for n in names if n not in G1_JOINT_NAMES]
    if unknown:
        raise ValueError(f"{path}: unknown joint names {unknown} in key 'joint_names'")
    if tuple(names) != G1_JOINT_NAMES:
        raise ValueError(f"{path}: key 'joint_names' is not in physiflow's G1 joint order; got {names}")


def read_npz(path: str | Path) -> MotionClip:
    """Read a BeyondMimic/holosoma NPZ clip (``fps``, ``joint_pos [T, 36]`` qpos, optional ``joint_names``)."""
    path = Path(path)
    try:
        archive = np.load(path, allow_pickle=False)
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as error:
        raise ValueError(f"{path}: not a readable NPZ archive ({error})") from None
    if not isinstance(archive, np.lib.npyio.NpzFile):
        raise ValueError(f"{path}: a single .npy array, not an NPZ archive with 'fps' and 'joint_pos'")
    with archive:
        fps = check_fps(np.asarray(_required(archive, "fps", path)).reshape(-1)[0], f"{path}: key 'fps'")
        try:
            qpos = np.asarray(_required(archive, "joint_pos", path), dtype=np.float64)
        except (TypeError, ValueError) as error:
            raise ValueError(f"{path}: key 'joint_pos' is not a numeric array ({error})") from None
        if "joint_names" in archive:
            _check_joint_names(archive["joint_names"], path)
    if qpos.ndim != 2 or qpos.shape[1] != 7 + len(G1_JOINT_NAMES):
        raise ValueError(f"{path}: key 'joint_pos' must have shape [T, 36] (MuJoCo qpos), got {qpos.shape}")
    return MotionClip(fps, qpos[:, :3], qpos[:, 3:7], qpos[:, 7:], name=path.stem, source=str(path))


def write_npz(clip: MotionClip, path: str | Path) -> Path:
    """Write ``clip`` in the layout read by :func:`read_npz` (with ``joint_names``)."""
    path = Path(path)
    with path.open("wb") as f:
        np.savez(f, fps=np.array(clip.fps), joint_pos=clip.qpos, joint_names=np.array(G1_JOINT_NAMES))
    return path


class RestrictedUnpickler(pickle.Unpickler):
    """Unpickler that rebuilds only numpy arrays/scalars and plain Python containers."""

    ALLOWED: ClassVar[set[tuple[str, str]]] = {
        ("numpy", "ndarray"), ("numpy", "dtype"),
        ("numpy.core.multiarray", "_reconstruct"), ("numpy._core.multiarray", "_reconstruct"),
        ("numpy.core.multiarray", "scalar"), ("numpy._core.multiarray", "scalar"),
        ("collections", "OrderedDict"),
    }  # fmt: skip
    _DTYPE_MODULES = ("numpy.dtypes",)

    def find_class(self, module: str, name: str):
        if (module, name) in self.ALLOWED or (module in self._DTYPE_MODULES and name.endswith("DType")):
            return super().find_class(module, name)
        raise pickle.UnpicklingError(f"refusing to load {module}.{name}: only numpy arrays and plain containers")


def read_pkl(path: str | Path) -> MotionClip:
    """Read a GMR pickle (``fps``, ``root_pos``, ``root_rot`` xyzw, ``dof_pos``) with a restricted unpickler."""
    path = Path(path)
    try:
        data = RestrictedUnpickler(io.BytesIO(path.read_bytes())).load()
    except pickle.UnpicklingError as error:
        raise ValueError(f"{path}: {error}") from None
    except (EOFError, ValueError, IndexError, TypeError) as error:
        raise ValueError(f"{path}: not a readable pickle ({type(error).__name__}: {error or 'empty file'})") from None
    if not isinstance(data, dict):
        raise ValueError(f"{path}: expected a dict, got {type(data).__name__}")
    fps = check_fps(_required(data, "fps", path), f"{path}: key 'fps'")
    root_rot = np.asarray(_required(data, "root_rot", path), dtype=np.float64)
    if root_rot.ndim != 2 or root_rot.shape[1] != 4:
        raise ValueError(f"{path}: key 'root_rot' must have shape [T, 4] (xyzw), got {root_rot.shape}")
    return MotionClip(fps, _required(data, "root_pos", path), _xyzw_to_wxyz(root_rot), _required(data, "dof_pos", path),
                      name=path.stem, source=str(path))


def write_pkl(clip: MotionClip, path: str | Path) -> Path:
    """Write ``clip`` as a GMR-style pickle (plain dict of numpy arrays)."""
    path = Path(path)
    payload = {"fps": clip.fps, "root_pos": np.array(clip.root_pos), "root_rot": _wxyz_to_xyzw(clip.root_quat),
               "dof_pos": np.array(clip.joint_pos)}
    path.write_bytes(pickle.dumps(payload, protocol=4))
    return path


def read_clips(directory: str | Path, *, fps: float = 60.0, pattern: str = "**/*.csv") -> list[MotionClip]:
    """All CSV clips under ``directory`` (sorted by path), read at ``fps``."""
    directory = Path(directory)
    files = sorted(directory.glob(pattern))
    if not files:
        raise FileNotFoundError(f"no motion files matching {pattern!r} under {directory}")
    return [read_csv(f, fps=fps) for f in files]
