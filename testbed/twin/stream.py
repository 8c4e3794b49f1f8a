"""The SUMO world in its own process, streaming ground-truth frames in batches.

Recording is two stages, SUMO stepping and RSU perception with tracking; on a
2-core machine running them in two processes takes SUMO's share off the wall
time (perception, the larger stage, sets the pace). The child owns SUMO (libsumo, one per process), steps it and writes
pickled batches to its stdout; the pipe's buffer is the backpressure. The
parent sees the same frames, in the same order, as an in-process ``SumoWorld``
gives, so a seed still fixes the whole recording.
"""

from __future__ import annotations

import os
import pickle
import signal
import subprocess
import sys
import tempfile
from typing import Any, Iterator

from testbed.errors import UserError

BATCH_FRAMES = 50


def child_main() -> None:
    """Entry of the world process: pickled arguments (hex) on stdin, pickled messages on stdout."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent decides when to stop
    # Keep the real stdout for the frame stream and point fd 1 at stderr, so that whatever
    # a library prints (libsumo does, at import) cannot corrupt the stream.
    out = os.fdopen(os.dup(1), "wb")
    os.dup2(2, 1)
    sys.stdout = sys.stderr
    from testbed.twin.world import SumoWorld

    args = pickle.loads(bytes.fromhex(sys.stdin.readline().strip()))
    frames = args.pop("frames")
    try:
        world = SumoWorld(**args)
    except UserError as exc:
        pickle.dump(("error", str(exc)), out)
        out.flush()
        return
    with world:
        pickle.dump(("world", {"profile": world.profile, "intersection": world.intersection}), out)
        done = 0
        while done < frames:
            batch = []
            for _ in range(min(BATCH_FRAMES, frames - done)):
                gt = world.step()
                batch.append((gt, world.objects_in_area(gt)))
            done += len(batch)
            try:
                pickle.dump(("frames", batch), out, protocol=pickle.HIGHEST_PROTOCOL)
                out.flush()
            except BrokenPipeError:
                return
        pickle.dump(("end", done), out)
        out.flush()


class WorldStream:
    """Iterate (GroundTruthFrame, objects in area) from a world running in a child process."""

    def __init__(self, frames: int, **world_args: Any) -> None:
        # stderr goes to a file: SUMO may print much more than a pipe holds, and a full
        # pipe nobody reads would stall the child
        self._stderr = tempfile.TemporaryFile()
        self.proc = subprocess.Popen(
            [sys.executable, "-c", "from testbed.twin.stream import child_main; child_main()"],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=self._stderr,
        )
        self.proc.stdin.write((pickle.dumps({"frames": frames, **world_args}).hex() + "\n").encode())
        self.proc.stdin.flush()
        kind, payload = self._read()
        if kind == "error":
            self.close()
            raise UserError(payload)
        self.profile = payload["profile"]
        self.intersection = payload["intersection"]

    def _read(self) -> tuple[str, Any]:
        try:
            return pickle.load(self.proc.stdout)
        except (EOFError, pickle.UnpicklingError):
            self._stderr.seek(0)
            err = self._stderr.read().decode(errors="replace").strip().splitlines()
            self.close()
            raise UserError(f"the SUMO world process ended early: {err[-1] if err else 'no message'}") from None

    def __iter__(self) -> Iterator[tuple[Any, int]]:
        """(GroundTruthFrame, objects in the intersection area) per step, in order."""
        while True:
            kind, payload = self._read()
            if kind == "end":
                return
            yield from payload

    def close(self) -> None:
        """Stop the child (if still running) and release its pipes; safe to call twice."""
        proc = self.proc
        if proc.poll() is None:
            proc.kill()
        proc.wait()
        for stream in (proc.stdin, proc.stdout, self._stderr):
            if stream and not stream.closed:
                stream.close()

    def __enter__(self) -> "WorldStream":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()
