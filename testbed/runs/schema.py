"""The tables of a run folder: every table a node writes, declared once.

``RUN/tables/<table>/<node>.parquet`` holds one table's rows from one node
(``testbed.runs.tables``). Each table is declared here, in :data:`TABLES`: its
name, who writes it, what one row is, and its columns with kind, unit and
meaning. The writer (``tables.Table``) checks every row against its table (an
unknown table or column, or a missing required column, is a :class:`SchemaError`
naming the table, the node and the column); the reader (``testbed.runs.reader``)
gives each column the dtype declared here; the docs table comes from
:func:`tables_markdown`. Readers name columns by the constants below, never by
string literals, so a renamed column breaks at import, not in a figure.

Kinds and dtypes on reading: ``float`` is float64 (a missing value is NaN);
``int`` is int64, or where a row has no value float64 with NaN (exact below 2**53)
except for a nanosecond stamp (unit ``ns``), which is then pandas' nullable Int64
with NA: float64 would round an epoch-ns stamp to ~256 ns; ``bool`` is bool, or object with None where a
row has no value; ``str`` stays pandas' string type. Times ending in ``_ns``
are ``time.time_ns()`` stamps of one host (wall clock, ns since the epoch).

A *required* column is in every row the writer gives (its value may be None
where the docs say so: a distance before the first pose); an *optional* one
only in some rows (a download that never started has no byte counts). A reader
may rely on a required column being in the frame: for a file written before the
column existed, the reader adds it, empty.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Any

import pandas as pd

__all__ = ["TABLES", "Column", "SchemaError", "TableSchema", "schema_of", "tables_markdown"]


class SchemaError(ValueError):
    """A row or a table that its declaration does not allow (a bug in the node that wrote it)."""


# ----------------------------------------------------------------------------- table names
CP_TX = "cp_tx"
CP_RX = "cp_rx"
CP_DIRECT = "cp_direct"
CP_REJECTS = "cp_rejects"
CAPACITY = "capacity"
CAV_STATE = "cav_state"
DOWNLOADS = "downloads"
DOWNLOAD_CHUNKS = "download_chunks"
LINK_STATE = "link_state"
WORLD_TICKS = "world_ticks"
PASSES = "passes"
AGENT_SERVED = "agent_served"
CP_FUSED = "cp_fused"
RSU_STALLS = "rsu_stalls"
RSU_REFUSED = "rsu_refused"
LINK_TIMING = "link_timing"

# ----------------------------------------------------------------------------- column names
NODE = "node"  # added by the reader: the node whose file held the row
CAV = "cav"
RSU = "rsu"
SEQ = "seq"
FRAME = "frame"
RUN_T = "run_t"
SEND_NS = "send_ns"
RECV_NS = "recv_ns"
LATENCY_MS = "latency_ms"
CHECK_MS = "check_ms"
BYTES = "bytes"
OBJECTS = "objects"
DISTANCE_M = "distance_m"
SENT = "sent"
WORLD_TO_SEND_MS = "world_to_send_ms"
REASON = "reason"
DETAIL = "detail"
OFFERED_MBPS = "offered_mbps"
PROBE_START_NS = "probe_start_ns"
WALL_NS = "wall_ns"
X, Y, YAW, V = "x", "y", "yaw", "v"
DRIVING = "driving"
IN_RANGE = "in_range"
WIFI_OPEN = "wifi_open"
MMWAVE_OPEN = "mmwave_open"
CP_AGE_MS = "cp_age_ms"
CP_FRESH = "cp_fresh"
CP_STATE = "cp_state"
TRUTH_IN_CP_RANGE = "truth_in_cp_range"
RSU_ALIVE = "rsu_alive"
RESUBSCRIBES = "resubscribes"
N_ONBOARD, N_CP, N_MATCHED, N_CP_ONLY = "n_onboard", "n_cp", "n_matched", "n_cp_only"
AGENT_LOADED = "agent_loaded"
IN_LOCAL_RANGE = "in_local_range"
MODE = "mode"
INFERENCE_MS = "inference_ms"
PLANNER_MS = "planner_ms"
CLOSED_LOOP = "closed_loop"
K = "k"
CONTROL_LATENCY_MS = "control_latency_ms"
NAME = "name"
OK = "ok"
CALLS = "calls"
T_SELECT_NS = "t_select_ns"
T_REQUEST_NS = "t_request_ns"
T_LAST_BYTE_NS = "t_last_byte_ns"
T_LOADED_NS = "t_loaded_ns"
IMAGE_BYTES = "image_bytes"
LATENCY_TO_LAST_BYTE_MS = "latency_to_last_byte_ms"
LATENCY_TO_LOADED_MS = "latency_to_loaded_ms"
RATE_MBPS = "rate_mbps"
RETRIES = "retries"
FAILOVERS = "failovers"
FAILBACKS = "failbacks"
REFETCHED_CHUNKS = "refetched_chunks"
CHUNKS_RESUMED = "chunks_resumed"
ENTERED_RANGE_NS = "entered_range_ns"
ASSOCIATE_MS = "associate_ms"
METADATA_MS = "metadata_ms"
BYTES_PER_TRANSPORT = {t: f"bytes_{t}" for t in ("mmwave", "wifi", "cellular")}
BUNDLE = "bundle"
CALL = "call"
CHUNK = "chunk"
KEY = "key"
TRANSPORT = "transport"
T_DONE_NS = "t_done_ns"
ATTEMPT = "attempt"
OUTCOME = "outcome"
T_NS = "t_ns"
LINK = "link"
UP = "up"
WHY = "why"
STEP_MS = "step_ms"
START_LATE_MS = "start_late_ms"
DEADLINE_MISS = "deadline_miss"
CONTROL_ON_TIME = "control_on_time"
CONTROL_FRAME = "control_frame"
V_R = "v_r"
DELTA = "delta"
DRIVE_MODE = "drive_mode"
PHASE = "phase"
EGO_COLLISIONS = "ego_collisions"
R_TOTAL = "r_total"
R_SAFETY = "r_safety"
TTC_S = "ttc_s"
STARTED = "started"
ENDED_BY = "ended_by"
ENTER_FRAME, ENTER_RUN_T, ENTER_WALL_NS = "enter_frame", "enter_run_t", "enter_wall_ns"
EXIT_FRAME, EXIT_RUN_T, EXIT_WALL_NS = "exit_frame", "exit_run_t", "exit_wall_ns"
STEPS = "steps"
NORMALIZED_REWARD = "normalized_reward"
MEAN_SAFETY, MEAN_EFFI, MEAN_DEV = "mean_safety", "mean_effi", "mean_dev"
TRAVEL_TIME_S = "travel_time_s"
MIN_TTC_S = "min_ttc_s"
COLLISIONS = "collisions"
COLLIDED_WITH = "collided_with"
NEAR_MISSES = "near_misses"
COMPLETED = "completed"
TIMED_OUT = "timed_out"
SUMO_COLLISIONS = "sumo_collisions"
PASSIVE_COLLISIONS = "passive_collisions"
LOCAL_STEPS = "local_steps"
CONTROL_MISSES = "control_misses"
DRIVE_COLLISIONS = "drive_collisions"
DRIVE_COLLIDED_WITH = "drive_collided_with"
START_EPISODE = "start_episode"
START_START_TIME_S = "start_start_time_s"
START_OBJECTS_IN_AREA = "start_objects_in_area"
START_DENSITY_CLASS = "start_density_class"
START_MATCHED = "start_matched"
PATH = "path"
ERROR = "error"
SOURCE = "source"
OBJECT_ID = "object_id"
FROM_RSU = "from_rsu"
EGO_DISTANCE_M = "ego_distance_m"
GT_ERROR_M = "gt_error_m"
GT_NEAREST = "gt_nearest"
GAP_S = "gap_s"
STALLS = "stalls"
RESTARTED = "restarted"
SERVICE = "service"
CLIENT = "client"
REFUSED = "refused"
DIRECTION = "direction"
PACKETS = "packets"
DELIVERED = "delivered"
EMULATED_DROPS = "emulated_drops"
KERNEL_DROPS = "kernel_drops"
SEND_ERRORS = "send_errors"
LATE = "late"
LATE_AFTER_MS = "late_after_ms"
RELEASE = "release"
ERR_P50_MS, ERR_P99_MS, ERR_MAX_MS = "err_p50_ms", "err_p99_ms", "err_max_ms"

KINDS = ("float", "int", "bool", "str")


@dataclass(frozen=True)
class Column:
    """One column of one table."""

    name: str
    kind: str  # one of KINDS
    unit: str  # "" for none
    meaning: str
    required: bool = True

    @property
    def dtype(self) -> str:
        """The dtype of the column in an empty frame (and of a full one without missing values)."""
        return {"float": "float64", "int": "int64", "bool": "bool", "str": "str"}[self.kind]


@dataclass(frozen=True)
class TableSchema:
    """One table: who writes it, what one row is, its columns."""

    name: str
    writer: str
    row: str
    columns: tuple[Column, ...]

    def __post_init__(self) -> None:
        names = [c.name for c in self.columns]
        if len(set(names)) != len(names) or NODE in names or any(c.kind not in KINDS for c in self.columns):
            raise SchemaError(f"table {self.name}: duplicate columns, a column named {NODE!r} or an unknown kind")
        object.__setattr__(self, "_known", frozenset(names))
        object.__setattr__(self, "_required", tuple(c.name for c in self.columns if c.required))

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(c.name for c in self.columns)

    @property
    def required(self) -> tuple[str, ...]:
        return self._required

    def column(self, name: str) -> Column:
        for c in self.columns:
            if c.name == name:
                return c
        raise SchemaError(f"table {self.name}: no column {name!r}; columns: {', '.join(self.names)}")

    def check_row(self, row: Mapping[str, Any], node: str) -> None:
        """Refuse a row with a column the table does not declare, or without a required one."""
        keys = row.keys()
        unknown = [k for k in keys if k not in self._known]
        if unknown:
            raise SchemaError(f"table {self.name}, node {node}: unknown column {unknown[0]!r} "
                              f"(declared: {', '.join(self.names)}; testbed/runs/schema.py)")
        missing = [c for c in self._required if c not in keys]
        if missing:
            raise SchemaError(f"table {self.name}, node {node}: row without the required column {missing[0]!r}")

    def empty(self) -> pd.DataFrame:
        """A frame with no row and every column of the table (and ``node``), typed."""
        return pd.DataFrame({NODE: pd.Series([], dtype="str"),
                             **{c.name: pd.Series([], dtype=c.dtype) for c in self.columns}})

    def typed(self, df: pd.DataFrame) -> pd.DataFrame:
        """``df`` with each declared column given its kind's dtype, and required columns the file lacks added
        (empty: a file written before the column existed). Undeclared columns are kept as they are."""
        out = df.copy()
        for c in self.columns:
            if c.name not in out:
                if not c.required:
                    continue
                out[c.name] = pd.Series([None] * len(out), index=out.index, dtype="object")
            try:
                out[c.name] = _cast(out[c.name], c.kind, exact=c.unit == "ns")
            except (ValueError, TypeError) as exc:
                raise SchemaError(f"table {self.name}: column {c.name!r} is not {c.kind}: {exc}") from None
        return out


def _cast(s: pd.Series, kind: str, exact: bool = False) -> pd.Series:
    """``s`` as ``kind``'s dtype; ``exact``: an int column with gaps as nullable Int64 (stamps), not float64."""
    if kind == "str":
        return s
    missing = s.isna()
    if kind == "int" and exact and missing.any():
        # from the values as given (ints from JSON lines or Int64 Parquet; an older file's float64 as it is)
        values = [None if m else int(v) for v, m in zip(s.tolist(), missing.tolist())]
        return pd.Series(pd.array(values, dtype="Int64"), index=s.index)
    if kind == "float" or (kind == "int" and missing.any()):
        return pd.to_numeric(s, errors="coerce").astype("float64")
    if kind == "int":
        return pd.to_numeric(s).astype("int64")
    if missing.any():  # bool with gaps: True / False / None
        return s.astype("object").where(~missing, None).map(lambda v: v if v is None else bool(v))
    return s.astype("bool")


def _cols(*spec: tuple) -> tuple[Column, ...]:
    return tuple(Column(*c) for c in spec)


_CAV = (CAV, "str", "", "the CAV")
_RSU = (RSU, "str", "", "the RSU")
_SEQ = (SEQ, "int", "", "the RSU's CP sequence number (one per message, per RSU)")

#: Every table a node writes.
TABLES: dict[str, TableSchema] = {t.name: t for t in (
    TableSchema(CP_TX, "RSU node (node id: the RSU)", "CP message the RSU published (or refused to)", _cols(
        _SEQ,
        (FRAME, "int", "", "the world's frame the message describes"),
        (RUN_T, "float", "s", "the frame's time since the drive started"),
        (SEND_NS, "int", "ns", "publish stamp, written into the message right before put"),
        (BYTES, "int", "B", "encoded message size (cp.encoding ros2, cpm: payload and attachment)"),
        (OBJECTS, "int", "", "objects in the message"),
        (WORLD_TO_SEND_MS, "float", "ms", "from the world's frame stamp to the publish stamp"),
        (SENT, "bool", "", "false: over the size zenoh's low-latency transport carries, or not encodable in "
                           "cp.encoding, not sent (counted)"),
        (REASON, "str", "", "why it was not sent: '' (sent), over_lowlatency_limit, not_encodable", False),
    )),
    TableSchema(CP_RX, "CAV node (node id: the CAV process)", "CP message received over the Wi-Fi link", _cols(
        _CAV, _RSU, _SEQ,
        (FRAME, "int", "", "the world's frame the message describes"),
        (SEND_NS, "int", "ns", "the RSU's publish stamp (from the message)"),
        (RECV_NS, "int", "ns", "receipt stamp, first thing in the subscriber's callback"),
        (LATENCY_MS, "float", "ms", "one-way CP latency: recv_ns - send_ns"),
        (BYTES, "int", "B", "message size"),
        (OBJECTS, "int", "", "objects in the message"),
        (DISTANCE_M, "float", "m", "the CAV's distance from the RSU at receipt (None before its first pose)"),
        (CHECK_MS, "float", "ms", "the CAV's checks of the message (decode, signature, freshness, plausibility, "
                                  "replay), from its receipt to its acceptance; absent in runs before them", False),
    )),
    TableSchema(CP_DIRECT, "CAV node", "the same CP message over the direct, unemulated path", _cols(
        _CAV, _RSU, _SEQ,
        (SEND_NS, "int", "ns", "the RSU's publish stamp"),
        (RECV_NS, "int", "ns", "receipt stamp"),
        (LATENCY_MS, "float", "ms", "the middleware's own cost: recv_ns - send_ns without a link"),
        (BYTES, "int", "B", "message size"),
    )),
    TableSchema(CP_REJECTS, "CAV node", "CP message the CAV refused (it did not decode or failed a check), dropped",
                _cols(
        _CAV, _RSU,
        (RECV_NS, "int", "ns", "receipt stamp"),
        (BYTES, "int", "B", "datagram size"),
        (REASON, "str", "", "the first check that failed (testbed.nodes.cp_auth.REJECT_REASONS): the decoder's "
                            "truncated, magic, version, length, oversize, absurd, flags; unsigned, signature, "
                            "unknown_signer, expired, wrong_rsu, stale, future, implausible, replay"),
        (DETAIL, "str", "", "the check's message (200 characters at most)"),
    )),
    TableSchema(CAPACITY, "CAV node (the probing CAV)", "capacity probe datagram received", _cols(
        _CAV, _RSU,
        (SEQ, "int", "", "the probe datagram's number"),
        (SEND_NS, "int", "ns", "the RSU's send stamp"),
        (RECV_NS, "int", "ns", "receipt stamp"),
        (BYTES, "int", "B", "datagram payload"),
        (OFFERED_MBPS, "float", "Mbit/s", "the rate the probe offered"),
        (PROBE_START_NS, "int", "ns", "when the CAV asked for the probe"),
    )),
    TableSchema(CAV_STATE, "CAV node", "CAV control step (10 Hz)", _cols(
        _CAV, _RSU,
        (RUN_T, "float", "s", "the world frame's time since the drive started"),
        (WALL_NS, "int", "ns", "the world frame's stamp"),
        (X, "float", "m", "position east of the RSU"),
        (Y, "float", "m", "position north of the RSU"),
        (YAW, "float", "rad", "heading, counter-clockwise from east"),
        (V, "float", "m/s", "speed"),
        (DRIVING, "bool", "", "the CAV has departed"),
        (DISTANCE_M, "float", "m", "distance from the RSU"),
        (IN_RANGE, "bool", "", "inside the Wi-Fi link's range (the CAV's own view)"),
        (WIFI_OPEN, "bool", "", "the Wi-Fi session is open"),
        (MMWAVE_OPEN, "bool", "", "the mmWave session is open"),
        (CP_AGE_MS, "float", "ms", "time since the newest accepted CP message was generated (its send_ns; None "
                                   "before the first)"),
        (CP_FRESH, "bool", "", "the newest accepted CP message was generated within cp.max_age_s (+ cp.skew_ms)"),
        (CP_STATE, "str", "", "the accepted CP stream: none (nothing yet), stale (stopped), empty (fresh, no "
                              "object), fresh", False),
        (TRUTH_IN_CP_RANGE, "int", "", "ground-truth objects other than the ego inside the RSU's sensor range "
                                       "(None: range unknown)", False),
        (RSU_ALIVE, "bool", "", "the RSU's liveliness token is seen"),
        (RESUBSCRIBES, "int", "", "Wi-Fi sessions reopened because no CP came (so far)"),
        (N_ONBOARD, "int", "", "objects of the CAV's own sensor"),
        (N_CP, "int", "", "objects of the CP message fused"),
        (N_MATCHED, "int", "", "CP objects matched to an onboard one"),
        (N_CP_ONLY, "int", "", "CP objects added (no onboard match)"),
        (AGENT_LOADED, "bool", "", "a verified local agent is loaded"),
        (IN_LOCAL_RANGE, "bool", "",
         "inside the local driving range: 15 m around the junction centre (drive.range_reference: rsu, the RSU)"),
        (MODE, "str", "", "who computed the control: local (the agent) or the onboard planner"),
        (INFERENCE_MS, "float", "ms", "the local agent's time for this step (None when it did not drive)"),
        (PLANNER_MS, "float", "ms", "the onboard planner's time for this step (None when it did not drive)"),
        (CLOSED_LOOP, "bool", "", "the CAV drives the world's ego (its control goes back)"),
        (K, "int", "", "the world's step number"),
        (CONTROL_LATENCY_MS, "float", "ms", "from the world's frame stamp to this step's control (closed loop)"),
    )),
    TableSchema(CP_FUSED, "CAV node", "fused object that CP gave or confirmed, per control step", _cols(
        _CAV, _RSU,
        (K, "int", "", "the world's step number"),
        (WALL_NS, "int", "ns", "the world frame's stamp"),
        (SOURCE, "str", "", "cp (only CP saw it) or both (an onboard object CP confirmed)"),
        (OBJECT_ID, "int", "", "the onboard track id, or the CP object id of a CP-only object"),
        (FROM_RSU, "int", "", "the numeric id of the RSU whose CP gave or confirmed it"),
        (X, "float", "m", "position east of the CAV's RSU (the CAV's frame)"),
        (Y, "float", "m", "position north of the CAV's RSU"),
        (EGO_DISTANCE_M, "float", "m", "distance to the ego's centre"),
        (GT_ERROR_M, "float", "m", "distance to the nearest ground-truth object other than the ego (None: none)"),
        (GT_NEAREST, "str", "", "that object's SUMO id"),
    )),
    TableSchema(DOWNLOADS, "CAV node", "agent download (one per CAV that entered range, agent not none)", _cols(
        _CAV, _RSU,
        (NAME, "str", "", "the bundle ('' when no agent was offered)"),
        (OK, "bool", "", "verified and loaded"),
        (REASON, "str", "", "why not ('' when ok): a refusal (rollback, expired, mix_and_match, wrong_target, "
         "unknown_target, wrong_key, bad_signature, metadata_invalid, oversize, bad_name, hash_mismatch, "
         "truncated, bad_chunk_header, index_inconsistent, load_failed), a stop (deadline, too_slow), incomplete, "
         "unavailable, "
         "internal_error, 'no agent offered' (testbed.nodes.download.REASONS)"),
        (T_REQUEST_NS, "int", "ns", "the image's first request (after the selection step; a selection that "
         "refused: its start)"),
        (DETAIL, "str", "", "the failure's detail", False),
        (CALLS, "int", "", "download calls (resumed after an outage of every link)", False),
        (T_SELECT_NS, "int", "ns", "the selection step's start: TUF metadata refresh and target choice", False),
        (METADATA_MS, "float", "ms", "the selection step: metadata refreshed and verified, the route's target "
         "chosen from the signed custom metadata (not counted as download)", False),
        (T_LAST_BYTE_NS, "int", "ns", "the last byte arrived", False),
        (T_LOADED_NS, "int", "ns", "the agent was verified and loaded", False),
        (BYTES, "int", "B", "bytes the download fetched (chunks; a resumed call's metadata too; the selection "
         "step's metadata not)", False),
        (IMAGE_BYTES, "int", "B", "the bundle's transfer image", False),
        (LATENCY_TO_LAST_BYTE_MS, "float", "ms", "image request to last byte", False),
        (LATENCY_TO_LOADED_MS, "float", "ms", "image request to a verified, loaded agent", False),
        (RATE_MBPS, "float", "Mbit/s", "bytes over image request to last byte", False),
        (RETRIES, "int", "", "chunk requests repeated", False),
        (FAILOVERS, "int", "", "switches to a worse link", False),
        (FAILBACKS, "int", "", "switches back to a better link", False),
        (REFETCHED_CHUNKS, "int", "", "chunks fetched again after a bad hash", False),
        (CHUNKS_RESUMED, "int", "", "chunks found on disk from an earlier call", False),
        (ENTERED_RANGE_NS, "int", "ns", "the CAV entered the Wi-Fi range", False),
        (ASSOCIATE_MS, "float", "ms", "wait for the first-choice radio's session (not counted as download)",
         False),
        *((col, "int", "B", f"bytes carried over the {t} transport", False) for t, col in BYTES_PER_TRANSPORT.items()),
    )),
    TableSchema(DOWNLOAD_CHUNKS, "CAV node", "chunk request (and the index's, chunk -1)", _cols(
        _CAV, _RSU,
        (BUNDLE, "str", "", "the bundle asked for"),
        (CALL, "int", "", "the download call (1, and more when resumed); 0: the selection step's metadata"),
        (NAME, "str", "", "the bundle (as the downloader names it)"),
        (CHUNK, "int", "", "chunk number; -1 for the index and each TUF metadata file (its key names it)"),
        (KEY, "str", "", "the key expression asked"),
        (TRANSPORT, "str", "", "the link that carried it"),
        (BYTES, "int", "B", "bytes received"),
        (T_REQUEST_NS, "int", "ns", "request"),
        (T_DONE_NS, "int", "ns", "reply complete (or given up)"),
        (ATTEMPT, "int", "", "attempt at this chunk"),
        (OUTCOME, "str", "", "ok, timeout, unreachable, error, remote, bad_hash, short, oversize (over its cap, "
         "not read), bad_header (a chunk reply whose LDCK header is not the chunk asked for)"),
    )),
    TableSchema(LINK_STATE, "links node (node id: links)", "link state change", _cols(
        (T_NS, "int", "ns", "when it changed"),
        (LINK, "str", "", "the link (<cav>.wifi, <cav>.mmwave, <rsu>.backhaul, ...)"),
        (IN_RANGE, "bool", "", "the CAV is inside the link's range"),
        (UP, "bool", "", "in range and not in an outage"),
        (DISTANCE_M, "float", "m", "the CAV's distance (None for start and outage rows)"),
        (WHY, "str", "", "start, range, outage on, outage off"),
    )),
    TableSchema(WORLD_TICKS, "world node (node id: world-<rsu>)", "world frame (10 Hz)", _cols(
        (FRAME, "int", "", "the step number"),
        (RUN_T, "float", "s", "time since the drive started"),
        (WALL_NS, "int", "ns", "the frame's stamp"),
        (STEP_MS, "float", "ms", "the step's compute time"),
        (START_LATE_MS, "float", "ms", "how late the step started"),
        (DEADLINE_MISS, "bool", "", "the step ended after its 100 ms"),
        (OBJECTS, "int", "", "ground-truth objects"),
        (CONTROL_ON_TIME, "bool", "", "closed loop: the control of the previous frame was there", False),
        (CONTROL_FRAME, "int", "", "closed loop: the frame the applied control came from", False),
        (V_R, "float", "m/s", "closed loop: the speed command applied", False),
        (DELTA, "float", "rad", "closed loop: the steering angle applied", False),
        (DRIVE_MODE, "str", "", "closed loop: who computed the control", False),
        (PHASE, "str", "", "closed loop: waiting, approach, pass, over", False),
        (EGO_COLLISIONS, "str", "", "closed loop: SUMO's collisions of the ego this step (comma-separated ids)",
         False),
        (R_TOTAL, "float", "", "closed loop, in the pass: the step's reward", False),
        (R_SAFETY, "float", "", "closed loop, in the pass: the step's safety term", False),
        (TTC_S, "float", "s", "closed loop, in the pass: the smallest time to collision", False),
    )),
    TableSchema(PASSES, "world node", "closed-loop pass through the local range (ground truth)", _cols(
        _CAV, _RSU,
        (STARTED, "bool", "", "the ego entered the local range"),
        (ENDED_BY, "str", "", "left the range, timed out, collision, never reached the local range, run ended"),
        (ENTER_FRAME, "int", "", "the step it entered (None when it did not)"),
        (ENTER_RUN_T, "float", "s", "when it entered"),
        (ENTER_WALL_NS, "int", "ns", "when it entered (wall clock)"),
        (EXIT_FRAME, "int", "", "the step the pass ended"),
        (EXIT_RUN_T, "float", "s", "when the pass ended"),
        (EXIT_WALL_NS, "int", "ns", "when the pass ended (wall clock)"),
        (COLLIDED_WITH, "str", "", "objects hit in the pass (comma-separated)"),
        (LOCAL_STEPS, "int", "", "steps in the pass driven by the local agent"),
        (CONTROL_MISSES, "int", "", "steps in the pass whose control came late"),
        (DRIVE_COLLISIONS, "int", "", "objects hit over the whole drive"),
        (DRIVE_COLLIDED_WITH, "str", "", "objects hit over the whole drive (comma-separated)"),
        (START_EPISODE, "int", "", "the episode whose start rule placed the ego (None: the scenario's)"),
        (START_START_TIME_S, "float", "s", "the world's time at the start"),
        (START_OBJECTS_IN_AREA, "int", "", "objects in the intersection area at the start"),
        (START_DENSITY_CLASS, "str", "", "their density class"),
        (START_MATCHED, "bool", "", "the start found the density class asked for"),
        (STEPS, "int", "", "steps in the pass", False),
        (NORMALIZED_REWARD, "float", "", "mean reward per step", False),
        (MEAN_SAFETY, "float", "", "mean safety term", False),
        (MEAN_EFFI, "float", "", "mean efficiency term", False),
        (MEAN_DEV, "float", "", "mean deviation term", False),
        (TRAVEL_TIME_S, "float", "s", "time inside the local range", False),
        (MIN_TTC_S, "float", "s", "smallest time to collision (inf: none)", False),
        (COLLISIONS, "int", "", "objects hit in the pass", False),
        (NEAR_MISSES, "int", "", "steps with a time to collision under the near-miss bound", False),
        (COMPLETED, "bool", "", "left the range at its exit without a collision", False),
        (TIMED_OUT, "bool", "", "the pass hit max_pass_s", False),
        (SUMO_COLLISIONS, "int", "", "SUMO's own collisions of the ego in the pass", False),
        (PASSIVE_COLLISIONS, "int", "", "of collisions, those the object drove into: the ego standing (< 0.5 m/s) "
         "or hit from behind by a faster object (testbed.rl.env.drove_into_ego)", False),
    )),
    TableSchema(AGENT_SERVED, "RSU node", "agent query the RSU answered", _cols(
        (T_NS, "int", "ns", "when the query came"),
        (PATH, "str", "", "the key asked (select, <bundle>/index, <bundle>/chunk/<k>)"),
        (BYTES, "int", "B", "reply size"),
        (OK, "bool", "", "answered without an error"),
        (ERROR, "str", "", "the error ('' when ok; 200 characters at most)"),
    )),
    TableSchema(RSU_STALLS, "RSU node", "stall of the RSU's own process (frozen past zenoh's lease), seen after it",
                _cols(
        (T_NS, "int", "ns", "when the RSU noticed it (its first turn after the stall)"),
        (GAP_S, "float", "s", "the monotonic clock's jump between two turns of its loop: about how long it was frozen"),
        (STALLS, "int", "", "stalls so far, this one included"),
        (RESTARTED, "bool", "", "the RSU re-executed itself after it, to free a listener the freeze wedged"),
    )),
    TableSchema(RSU_REFUSED, "RSU node", "requests to the RSU's probe or agents queryable it refused at once, counted "
                "(testbed.nodes.limits; at most one row a second per service, client and reason)", _cols(
        (T_NS, "int", "ns", "when the RSU wrote the count"),
        (SERVICE, "str", "", "probe (the capacity probe) or agents (the agents queryable)"),
        (CLIENT, "str", "", "who asked, as the query names itself: its cav=, else the session id it sent, '-' none, "
         "'?' not an id, '*' one past the 64 names the RSU remembers"),
        (REASON, "str", "", "bad_request, disabled (no probe in this scenario), total or per_client (concurrency), "
         "rate (the token bucket), stopping"),
        (REFUSED, "int", "", "refusals since this service, client and reason's previous row"),
    )),
    TableSchema(LINK_TIMING, "links node (node id: links), at the end of the run",
                "link, direction and transport that carried traffic: the emulator's own timing error and faults "
                "(testbed.net.timing, docs/links.md)", _cols(
        (LINK, "str", "", "the link's name in the plan"),
        (DIRECTION, "str", "", "down (RSU side to the CAV) or up"),
        (TRANSPORT, "str", "", "udp or tcp (socket relays), or ip (a link shell's other IP packets, and its "
                               "TUN devices' kernel drops)"),
        (RELEASE, "str", "", "the path that read and sent them: python (reactor timers), compiled (the release "
         "thread), compiled-tcp (TCP records on it, read by the reactor), compiled-reader (TCP read by the "
         "compiled reader and written by the release thread); None where the writer does not say (link shell)"),
        (PACKETS, "int", "", "datagrams, or TCP segments, that entered the emulated link (duplicates not counted)"),
        (DELIVERED, "int", "", "sent on by the relay"),
        (EMULATED_DROPS, "int", "", "dropped by the link model (lost, queue_drop, outage, mtu_drop): the emulated "
         "link's behaviour"),
        (KERNEL_DROPS, "int", "", "datagrams the kernel dropped before the relay read them: the emulator's fault, "
         "not in emulated_drops"),
        (SEND_ERRORS, "int", "", "sends that failed (fate error): the emulator's fault"),
        (LATE, "int", "", "delivered packets sent more than late_after_ms after their scheduled egress (None: a log "
         "without schedule)"),
        (LATE_AFTER_MS, "float", "ms", "the lateness threshold used"),
        (ERR_P50_MS, "float", "ms", "actual - scheduled egress, median over delivered packets (NaN: none)"),
        (ERR_P99_MS, "float", "ms", "actual - scheduled egress, 99th percentile"),
        (ERR_MAX_MS, "float", "ms", "actual - scheduled egress, maximum"),
    )),
)}


def schema_of(table: str, node: str = "?") -> TableSchema:
    """The declaration of ``table``; an undeclared table is a :class:`SchemaError` naming it and ``node``."""
    try:
        return TABLES[table]
    except KeyError:
        raise SchemaError(f"table {table!r}, node {node}: no such table (declared: {', '.join(TABLES)}; "
                          "testbed/runs/schema.py)") from None


def tables_markdown(names: Iterable[str] | None = None) -> str:
    """The tables as Markdown (one section per table: its columns with kind, unit and meaning)."""
    out = []
    for name in names or TABLES:
        t = TABLES[name]
        out.append(f"### `{t.name}`: one row per {t.row} ({t.writer})\n")
        out.append("| column | kind | unit | meaning |\n| --- | --- | --- | --- |")
        for c in t.columns:
            opt = "" if c.required else " (not in every row)"
            out.append(f"| `{c.name}` | {c.kind} | {c.unit} | {c.meaning}{opt} |")
        out.append("")
    return "\n".join(out)


if __name__ == "__main__":  # docs/tables.md: python3 -m testbed.runs.schema > docs/tables.md
    import sys

    sys.stdout.write(
        "<!-- Generated from testbed/runs/schema.py by `python3 -m testbed.runs.schema > docs/tables.md`; "
        "do not edit (tests/runs/test_schema_docs.py holds it equal). -->\n\n"
        "# The run tables\n\n"
        "`RUN/tables/<table>/<node>.parquet`: one file per table and node (docs/nodes.md, \"The run folder\"). "
        "`testbed.runs.reader.open_run(run).table(name)` reads one table over all nodes, each column with the "
        "dtype its kind gives (`float` float64, NaN where missing; `int` int64, or float64 with NaN, except "
        "a nanosecond stamp (`ns`) with gaps: nullable Int64 with NA, exact; `bool`, or "
        "object with None; `str` string); the reader adds a `node` column. Times ending in `_ns` are "
        "`time.time_ns()` stamps of the run's host. A column marked \"not in every row\" is optional; every "
        "other one is in every row the writer gives.\n\n"
        + tables_markdown())
