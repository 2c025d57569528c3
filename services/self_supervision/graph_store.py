"""The Mission Graph's durable store: SQLite (stdlib ``sqlite3``) in WAL mode.

Layout:
- ``nodes``: one row per node: stamp, frame_seq, camera and pose as JSON, the camera position
  (columns, so a person can find nodes by place with the sqlite3 shell) and the dense features as one BLOB, pixel-major
  (H*W, C) so a pixel's feature vector is contiguous.
- ``labels``: the supervision mask, sparse: one row per labelled pixel of a node with the
  running sums of friction and stiffness and the number of footprints that covered it.
  The mask is sum / count (the mean of every footprint at that pixel); unlabelled pixels
  have no row. Writing a foothold touches only the pixels it covers.
- ``footholds``: every foothold kept, so a node added later is labelled by footholds already
  walked.

Nodes and footholds keep the world frame their positions are in (the messages' header frame_id):
positions of two frames are not comparable, so a foothold labels only nodes of its own frame.

Every mutation of the graph is one transaction, committed before the call returns, with
``synchronous=FULL``: once a method returns, its node or label survives kill -9 (and power loss).
"""

from __future__ import annotations

import sqlite3
from collections.abc import Iterator
from contextlib import closing, contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from proto.messages import DEFAULT_FRAME, CameraModel, Pose
from services.self_supervision.foothold_projector import camera_position
from shared.atomic_file import why_no_file_can_be_at

# Version 1 had no frame_id: its rows were in the one frame every producer then published, the
# default one (the column's default), which no current simulator frame is. The last column, so
# ALTER TABLE ... ADD COLUMN gives a version 1 store exactly SCHEMA's layout.
_FRAME_COLUMN = f"frame_id TEXT NOT NULL DEFAULT '{DEFAULT_FRAME}'"
_FRAMED_TABLES = ("nodes", "footholds")

SCHEMA = f"""
CREATE TABLE IF NOT EXISTS nodes (
    id INTEGER PRIMARY KEY,
    stamp_ns INTEGER NOT NULL,
    frame_seq INTEGER NOT NULL,
    camera TEXT NOT NULL,
    pose TEXT NOT NULL,
    cam_x REAL NOT NULL, cam_y REAL NOT NULL, cam_z REAL NOT NULL,
    feature_dtype TEXT NOT NULL,
    channels INTEGER NOT NULL,
    features BLOB NOT NULL,
    {_FRAME_COLUMN}
);
CREATE TABLE IF NOT EXISTS labels (
    node_id INTEGER NOT NULL REFERENCES nodes(id) ON DELETE CASCADE,
    pixel INTEGER NOT NULL,
    friction_sum REAL NOT NULL,
    stiffness_sum REAL NOT NULL,
    count INTEGER NOT NULL,
    PRIMARY KEY (node_id, pixel)
) WITHOUT ROWID;
CREATE TABLE IF NOT EXISTS footholds (
    id INTEGER PRIMARY KEY,
    stamp_ns INTEGER NOT NULL,
    foot INTEGER NOT NULL,
    x REAL NOT NULL, y REAL NOT NULL, z REAL NOT NULL,
    friction REAL NOT NULL,
    stiffness REAL NOT NULL,
    radius REAL NOT NULL,
    {_FRAME_COLUMN}
);
"""

STORE_VERSION = 2  # PRAGMA user_version of a store with SCHEMA; 0 is a new file

_UPSERT_LABEL = """
INSERT INTO labels (node_id, pixel, friction_sum, stiffness_sum, count) VALUES (?, ?, ?, ?, 1)
ON CONFLICT (node_id, pixel) DO UPDATE SET
    friction_sum = friction_sum + excluded.friction_sum,
    stiffness_sum = stiffness_sum + excluded.stiffness_sum,
    count = count + 1
"""


@dataclass(frozen=True)
class StoredFoothold:
    id: int
    stamp_ns: int
    foot: int
    position: tuple[float, float, float]
    friction: float
    stiffness: float
    radius: float
    frame_id: str


@dataclass(frozen=True)
class StoredNode:
    id: int
    stamp_ns: int
    frame_seq: int
    camera: CameraModel
    pose: Pose
    features: np.ndarray  # (H*W, C), the dtype it arrived in
    frame_id: str


@dataclass(frozen=True)
class Footprint:
    """One foothold's footprint in one node's image: the pixels it covers and the values it adds."""

    pixels: np.ndarray
    friction: float
    stiffness: float


class StoreError(ValueError):
    """A store file this code cannot use as it is; the file is left untouched."""


def _layout(db: sqlite3.Connection) -> dict[str, tuple[list[tuple], list[tuple]]]:
    """Each table's columns and foreign keys: a labels table without ON DELETE CASCADE would keep
    an evicted node's labels, for the next node given its id."""
    # sqlite_* tables are SQLite's own (ANALYZE statistics, for one), not the store's layout.
    tables = [
        r[0]
        for r in db.execute(
            "SELECT name FROM sqlite_master WHERE type = 'table' AND name NOT LIKE 'sqlite\\_%' ESCAPE '\\' ORDER BY name"
        )
    ]
    return {
        t: (
            [tuple(c[1:]) for c in db.execute(f"PRAGMA table_info({t})")],
            sorted(tuple(k[2:]) for k in db.execute(f"PRAGMA foreign_key_list({t})")),
        )
        for t in tables
    }


def _expected_layout() -> dict[str, tuple[list[tuple], list[tuple]]]:
    with closing(sqlite3.connect(":memory:")) as db:
        db.executescript(SCHEMA)
        return _layout(db)


class GraphStore:
    def __init__(self, path: str | Path):
        self.path = Path(path)
        self._db = self._connect()
        try:
            self._open()
        except sqlite3.DatabaseError as exc:
            self._db.close()
            raise StoreError(
                f"{self.path}: not a usable Mission Graph store ({exc}); move it aside to start anew"
            ) from exc
        except StoreError:
            self._db.close()
            raise

    def _connect(self) -> sqlite3.Connection:
        """A connection to the store file, its folder made if need be; StoreError where no store
        file can be (SQLite's own error says only "unable to open database file")."""
        why = why_no_file_can_be_at(self.path, "store file")
        if why is not None:
            raise StoreError(f"{self.path}: {why}; point store_path at a file elsewhere")
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            # isolation_level=None: transactions are explicit (BEGIN IMMEDIATE ... COMMIT).
            return sqlite3.connect(self.path, isolation_level=None)
        except (OSError, sqlite3.Error) as exc:  # a folder this process may not write, for one
            raise StoreError(f"{self.path}: cannot open a store there ({exc})") from exc

    def _open(self) -> None:
        version = self._db.execute("PRAGMA user_version").fetchone()[0]
        if version not in (0, 1, STORE_VERSION):
            raise StoreError(
                f"{self.path}: store version {version}, this ptp reads version {STORE_VERSION}; "
                "move it aside or point store_path elsewhere"
            )
        # CREATE TABLE IF NOT EXISTS would keep a table of another layout: check before writing
        # anything. Missing tables are fine (a new file, or one killed while being created).
        if version == 1:
            self._upgrade_from_version_1()  # checks the layout it makes before it commits
        else:
            self._check_layout()
        self._db.execute("PRAGMA journal_mode=WAL")
        self._db.execute("PRAGMA synchronous=FULL")
        self._db.execute("PRAGMA foreign_keys=ON")
        self._db.executescript(SCHEMA)
        if version == 0:
            self._db.execute(f"PRAGMA user_version = {STORE_VERSION}")

    def _check_layout(self) -> None:
        found, expected = _layout(self._db), _expected_layout()
        if any(table not in expected or columns != expected[table] for table, columns in found.items()):
            raise StoreError(
                f"{self.path}: its tables are not the layout this ptp writes; move it aside or point store_path elsewhere"
            )

    def _upgrade_from_version_1(self) -> None:
        # One transaction (SQLite's ALTER TABLE and user_version are transactional): a store
        # whose tables turn out not to be version 1's is left as it was. The version is read
        # again inside it: another process may have upgraded the store while this one waited.
        with self._transaction() as db:
            if db.execute("PRAGMA user_version").fetchone()[0] == 1:
                for table in _FRAMED_TABLES:
                    db.execute(f"ALTER TABLE {table} ADD COLUMN {_FRAME_COLUMN}")
                db.execute(f"PRAGMA user_version = {STORE_VERSION}")
            self._check_layout()

    def close(self) -> None:
        self._db.close()

    @contextmanager
    def _transaction(self) -> Iterator[sqlite3.Connection]:
        self._db.execute("BEGIN IMMEDIATE")
        try:
            yield self._db
            self._db.execute("COMMIT")
        except BaseException:
            # Also after a failed COMMIT (disk full, I/O error): left open, the transaction would
            # make every later BEGIN fail.
            if self._db.in_transaction:
                self._db.execute("ROLLBACK")
            raise

    # --- writes: one transaction each --------------------------------------------------------

    def add_node(
        self,
        stamp_ns: int,
        frame_seq: int,
        camera: CameraModel,
        pose: Pose,
        features: np.ndarray,
        frame_id: str,
        footprints: list[Footprint],
        evict_node_ids: list[int],
    ) -> int:
        """Insert a node with the labels of stored footholds and evict nodes, atomically."""
        position = camera_position(camera)
        with self._transaction() as db:
            self._delete_nodes(db, evict_node_ids)
            cur = db.execute(
                "INSERT INTO nodes (stamp_ns, frame_seq, camera, pose, cam_x, cam_y, cam_z, "
                "feature_dtype, channels, features, frame_id) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                (
                    stamp_ns,
                    frame_seq,
                    camera.model_dump_json(),
                    pose.model_dump_json(),
                    *(float(p) for p in position),
                    str(features.dtype),
                    int(features.shape[1]),
                    np.ascontiguousarray(features).tobytes(),
                    frame_id,
                ),
            )
            node_id = int(cur.lastrowid)
            self._write_labels(db, [(node_id, f) for f in footprints])
        return node_id

    def add_foothold(
        self,
        stamp_ns: int,
        foot: int,
        position,
        friction: float,
        stiffness: float,
        radius: float,
        frame_id: str,
        footprints: list[tuple[int, Footprint]],
        evict_foothold_ids: list[int],
    ) -> int:
        """Insert a foothold with the labels it gives existing nodes, atomically."""
        with self._transaction() as db:
            if evict_foothold_ids:
                db.executemany("DELETE FROM footholds WHERE id = ?", [(i,) for i in evict_foothold_ids])
            cur = db.execute(
                "INSERT INTO footholds (stamp_ns, foot, x, y, z, friction, stiffness, radius, frame_id) "
                "VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?)",
                (stamp_ns, foot, *(float(p) for p in position), friction, stiffness, radius, frame_id),
            )
            self._write_labels(db, footprints)
        return int(cur.lastrowid)

    @staticmethod
    def _delete_nodes(db: sqlite3.Connection, node_ids: list[int]) -> None:
        if node_ids:
            db.executemany("DELETE FROM nodes WHERE id = ?", [(i,) for i in node_ids])

    @staticmethod
    def _write_labels(db: sqlite3.Connection, footprints: list[tuple[int, Footprint]]) -> None:
        rows = [(node_id, p, f.friction, f.stiffness) for node_id, f in footprints for p in f.pixels.tolist()]
        if rows:
            db.executemany(_UPSERT_LABEL, rows)

    # --- reads: used once, at start-up ----------------------------------------------------

    def load_nodes(self) -> list[StoredNode]:
        nodes = []
        for row in self._db.execute(
            "SELECT id, stamp_ns, frame_seq, camera, pose, feature_dtype, channels, features, frame_id "
            "FROM nodes ORDER BY id"
        ):
            node_id, stamp_ns, frame_seq, camera, pose, dtype, channels, blob, frame_id = row
            try:  # rows of the right layout can still hold what no write of ours makes
                features = np.frombuffer(blob, dtype=dtype).reshape(-1, channels)
                camera_model, pose_model = CameraModel.model_validate_json(camera), Pose.model_validate_json(pose)
            except (TypeError, ValueError) as exc:  # an unknown dtype, zero channels, bad JSON
                raise self._unreadable(f"node {node_id}: {type(exc).__name__}: {exc}") from None
            grid = camera_model.width * camera_model.height
            if features.shape[0] != grid:  # one row per grid pixel: sampling indexes rows by pixel
                raise self._unreadable(f"node {node_id} has {features.shape[0]} feature rows for its {grid}-pixel grid")
            nodes.append(StoredNode(node_id, stamp_ns, frame_seq, camera_model, pose_model, features, frame_id))
        return nodes

    def load_labels(self, node: StoredNode) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(pixels, friction sums, stiffness sums, counts) of one node's labelled pixels."""
        rows = self._db.execute(
            "SELECT pixel, friction_sum, stiffness_sum, count FROM labels WHERE node_id = ? ORDER BY pixel",
            (node.id,),
        ).fetchall()
        a = np.array(rows, dtype=np.float64).reshape(-1, 4)
        pixels = a[:, 0].astype(np.int64)
        grid = node.camera.width * node.camera.height
        if pixels.size and not (pixels.min() >= 0 and pixels.max() < grid):  # numpy would wrap a negative one
            raise self._unreadable(f"node {node.id} has a label pixel outside its {grid}-pixel grid")
        return pixels, a[:, 1], a[:, 2], a[:, 3].astype(np.int64)

    def _unreadable(self, why: str) -> StoreError:
        return StoreError(f"{self.path}: a stored row this ptp cannot read ({why}); move it aside to start anew")

    def load_footholds(self) -> list[StoredFoothold]:
        return [
            StoredFoothold(
                id=r[0],
                stamp_ns=r[1],
                foot=r[2],
                position=(r[3], r[4], r[5]),
                friction=r[6],
                stiffness=r[7],
                radius=r[8],
                frame_id=r[9],
            )
            for r in self._db.execute(
                "SELECT id, stamp_ns, foot, x, y, z, friction, stiffness, radius, frame_id FROM footholds ORDER BY id"
            )
        ]
