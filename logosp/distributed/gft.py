"""The sparse GFT grouper with its rows on Ray workers: :class:`DistributedGFTGrouper`.

The algorithm is :func:`logosp.grouping.block_gft.fit_blocks` over
:class:`~logosp.grouping.row_block.RowBlock` objects; this module only places one block in each
of ``num_workers`` Ray actors (a placement group with the ``SPREAD`` strategy) and moves
payloads between them (:class:`RayExecutor`).

Control plane. Every actor holds the handles of all the others: an exchange (rows moved to
their owner, kNN queries, reversed edges, the halo rows of a product) is one call per actor,
which sends each payload straight to the actor that needs it and waits for its own. The
eigensolver's loops run on the actors as block programs (:meth:`RayExecutor.run`): a whole
restart cycle of the filtered Lanczos, its halo products (sent only to the actors that need
the rows) and its Gram-Schmidt sums (an allreduce: the partials gathered in ``ceil(log2 W)``
rounds of one message per actor, then summed in block order on every actor), is one call per
actor. The driver issues O(W) calls per exchange, or per restart cycle, owns only
their W small results (reductions, counts, the cycle's projected matrix), never a per-pair
object, and receives at the end the labels.

Faults. Every wait has a timeout (:class:`WaitClock`: a multiple of the longest wait so far,
with a floor); a worker that dies or does not answer becomes a
:class:`~logosp.exceptions.WorkerLostError` naming it and the stage. The fit keeps the blocks'
state after each completed stage (:class:`~logosp.grouping.block_gft.Checkpoint`): its
arrays in a file of the actor's node's disk (``checkpoint_dir``; :mod:`logosp.utils.spill`),
the rest in the object store (results owned by the driver, which outlive the actor that made
them), so a lost worker is replaced and the fit resumes after the last completed stage.
"""

from __future__ import annotations

import contextlib
import logging
import numbers
import os
import re
import threading
import time
import warnings

import numpy as np
from sklearn.base import BaseEstimator, ClusterMixin, TransformerMixin
from sklearn.utils.validation import check_is_fitted

from logosp.exceptions import (
    CheckpointLostError,
    ConfigError,
    InputError,
    LogospError,
    WorkerLostError,
    WriteError,
)
from logosp.grouping.gft import GFTGrouper, Interval, Options, validate_parameters
from logosp.grouping.steps import (
    GrouperParameterError,
    check_groups_fit_patterns,
    check_init_finite,
    check_init_shape,
    resolve_weighting,
)
from logosp.grouping.block_eigen import BlockProgram, BlockStep, Halo
from logosp.grouping.row_block import RowBlock, peak_rss_gib
from logosp.utils import check_random_state
from logosp.utils.fs import is_uri
from logosp.utils.spill import SpilledState, spill, unspill

__all__ = ["DistributedGFTGrouper", "RayExecutor", "WaitClock", "WorkerLostError",
           "release_idle_workers"]

log = logging.getLogger(__name__)


#: The concurrency group of the actors' calls that must run while an exchange waits.
_EXCHANGE = {"concurrency_group": "exchange"}


class _BlockActor:
    """A Ray actor holding one :class:`~logosp.grouping.row_block.RowBlock`, exchanging
    payloads with its peers' actors directly (:meth:`exchange`).

    Two threads (Ray concurrency groups): the block's calls run one at a time in the order
    the driver sent them; the "exchange" group's thread takes the peers' payloads (and
    pings) meanwhile."""

    def __init__(self, threads: int):
        # read by torch, faiss (OpenMP) and BLAS when they are first imported (lazily: an
        # actor that only checks shards never loads torch)
        for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
            os.environ[var] = str(threads)
        # A Ray worker has imported numpy (and with it OpenBLAS, sized to the machine)
        # before this runs, so the variables above come too late for it: two workers of
        # one CPU each ran two BLAS threads each on two cores (benchmarks/README.md).
        from threadpoolctl import threadpool_limits

        self._limits = threadpool_limits(limits=threads)
        # the kNN and product kernels' libraries now, within the start's timeout: imported
        # by a stage's first call they took over 10 s on a loaded machine, a wait the
        # stage timeouts (measured on the calls before) took for a stuck worker
        import importlib

        for lib in ("faiss", "torch"):
            importlib.import_module(lib)

        self.block = None
        self.peers: list = []
        self._ck_files: set = set()  # this block's checkpoint files on this node's disk
        self._inbox: dict = {}  # exchange tag -> {sender: payload}
        self._arrived = threading.Condition()
        self._abort = False

    def _clear_exchanges(self):
        with self._arrived:
            self._inbox.clear()
            self._abort = False

    def reset(self, index, n_blocks, dtype):
        """A fresh, empty block (the previous fit's rows freed); peak RSS counted anew."""
        import gc

        from logosp.grouping.row_block import reset_peak_rss

        self._clear_exchanges()
        self.block = None
        self._drop_checkpoints(self._ck_files, folders=True)
        gc.collect()
        reset_peak_rss()
        if index is not None:
            self.block = RowBlock(index, n_blocks, dtype)
        return os.getpid()

    # ping, deliver and abort are called in the "exchange" concurrency group (_EXCHANGE),
    # whose own thread serves them while the block's thread waits in an exchange
    def ping(self):
        return os.getpid()

    def deliver(self, tag, sender, payload):
        """A payload of exchange ``tag`` from block ``sender`` (a peer's call)."""
        with self._arrived:
            self._inbox.setdefault(tag, {})[sender] = payload
            self._arrived.notify_all()

    def abort(self):
        """End the exchanges waiting or queued here (a peer was lost) until the next reset
        or restore."""
        with self._arrived:
            self._abort = True
            self._arrived.notify_all()

    def set_peers(self, peers):
        """The handles of every block's actor, in block order (this one included)."""
        self.peers = list(peers)

    def _swap(self, tag, timeout, out, sources=None, meanwhile=None):
        """Each payload of ``out`` (one per block) straight to its block's actor
        (``deliver``); the payloads addressed here, in block order (this block's own
        included), once all have arrived. ``sources``: a sparse exchange
        (:class:`~logosp.grouping.block_eigen.Halo`): only the payloads that are not None
        are sent, and only those of the blocks in ``sources`` awaited (None from the rest);
        ``meanwhile``, the Halo's work that needs no payload, runs after the sends (while
        the peers' payloads travel; the "exchange" thread takes them meanwhile).

        Waits at most ``timeout`` seconds for them; a peer that sent nothing by then is
        named in a :class:`~logosp.exceptions.WorkerLostError` (the driver names the one
        that stopped answering)."""
        me = self.block.index
        W = len(self.peers)
        for j, p in enumerate(out):
            if j != me and (sources is None or p is not None):
                # a plain exchange sends None too: the receiver counts every peer's answer
                self.peers[j].deliver.options(**_EXCHANGE).remote(tag, me, p)
        if meanwhile is not None:
            meanwhile()
        expect = set(range(W)) - {me} if sources is None else set(sources)
        with self._arrived:
            done = self._arrived.wait_for(
                lambda: self._abort or expect <= self._inbox.get(tag, {}).keys(), timeout)
            got = self._inbox.pop(tag, {})
            if self._abort or not done:
                missing = sorted(expect - set(got))
                raise WorkerLostError(
                    "exchange aborted" if self._abort else
                    f"no payload from blocks {missing} within {timeout:.0f} s", missing)
        return [out[me] if i == me else got.get(i) for i in range(W)]

    def exchange(self, tag, timeout, send, send_args, recv, recv_args):
        """``send`` here, its payloads to their blocks' actors, then ``recv`` with the
        payloads addressed here (:meth:`_swap`)."""
        out = send(self.block, *send_args)
        return recv(self.block, *recv_args, self._swap(tag, timeout, out))

    def run(self, tag, timeout, program, args):
        """The block's :data:`~logosp.grouping.block_eigen.BlockProgram`: each exchange it
        yields is a :meth:`_swap` with the peers (tags ``(tag, 0)``, ``(tag, 1)``, ...,
        each wait at most ``timeout``); its return value."""
        gen = program(self.block, len(self.peers), *(self._resolve(a) for a in args))
        value, s = None, 0
        while True:
            try:
                out = gen.send(value)
            except StopIteration as stop:
                return stop.value
            if isinstance(out, Halo):
                value = self._swap((tag, s), timeout, out.out, out.sources, out.meanwhile)
            else:
                value = self._swap((tag, s), timeout, out)
            s += 1

    def snapshot(self, exclude, where=None):
        """The block's state as this task's first result (an object the driver owns, in
        this node's object store, which outlives this process) and True.

        ``where``, ``(folder, fit_name, number, drop)``: the state's arrays in a file of
        ``folder`` on this node's disk instead (``"auto"``: the node's temporary folder;
        :func:`~logosp.utils.spill.spill`), the result holding the rest; the files of this
        block's snapshots numbered in ``drop`` (let go of by the driver) removed."""
        state = self.block.state(tuple(exclude))
        if where is None:
            return state, True
        folder, name, number, drop = where
        self._drop_checkpoints([self._ck_path(folder, name, k) for k in drop])
        path = self._ck_path(folder, name, number)
        try:
            state = spill(state, path)
        except OSError as exc:  # not a folder, not writable, disk full
            import socket

            raise WriteError(
                f"checkpoint_dir={folder!r}: cannot write block {self.block.index}'s "
                f"checkpoint '{path}' on node {socket.gethostname()} ({exc}); give a folder "
                "every worker node can write, with room for its blocks' states, or "
                "checkpoint_dir=None to keep them in the object store") from None
        self._ck_files.add(path)
        return state, True

    def _ck_path(self, folder, name, number) -> str:
        return os.path.join(_checkpoint_root(folder, name),
                            f"block{self.block.index}-{int(number):04d}.npz")

    def _drop_checkpoints(self, paths, folders: bool = False) -> None:
        """Remove checkpoint files of this node's disk; with ``folders``, their fit's
        folder too once empty (only at a reset, which no block's snapshot runs beside: a
        folder removed between another block's making it and writing there would fail
        that write)."""
        for path in list(paths):
            with contextlib.suppress(FileNotFoundError):
                os.remove(path)
            if folders:
                with contextlib.suppress(OSError):  # not empty: another block's files
                    os.rmdir(os.path.dirname(path))
            self._ck_files.discard(path)

    def restore(self, rows, rest):
        """The block from its checkpoint (:meth:`RowBlock.from_state`; each a state or a
        :class:`~logosp.utils.spill.SpilledState` read from this node's disk), with the
        features and search rows this actor's block had (a survivor of the lost stage:
        placement fixed them, no stage writes them), else none
        (:meth:`RowBlock.restore_rows`: read again by route when a stage needs them).
        Returns the pid and whether it kept them.

        ``rows`` and ``rest`` come as one-ref lists (None: no ``rest``), fetched here.
        This block's other checkpoint files (a lost worker's, a snapshot not committed) are
        removed. :class:`~logosp.exceptions.CheckpointLostError` for a file that is gone
        (the checkpoint was on another node's disk, or removed) or damaged, and for a
        state lost from the object store (its node gone)."""
        import gc
        import glob

        rows, rest = _fetch_checkpoint(rows), _fetch_checkpoint(rest)
        files = {st.path for st in (rows, rest) if isinstance(st, SpilledState)}
        self._ck_files |= files  # this block's now (a reset removes them, even unreadable)
        placed = unspill(rows)  # the rows' numbers: small beside the later stages' state
        old = self.block
        own = ((old.F, old.Z) if old is not None and old.F is not None
               and np.array_equal(old.orig, placed["orig"]) else None)
        self._clear_exchanges()
        self.block = old = None
        gc.collect()
        block = RowBlock.from_state(placed, *([unspill(rest)] if rest is not None else []))
        kept = block.restore_rows(own)
        self.block = block
        for path in files:
            mine = glob.glob(os.path.join(glob.escape(os.path.dirname(path)),
                                          f"block{block.index}-*"))  # a killed write's .tmp too
            self._drop_checkpoints(set(mine) - files)
        return os.getpid(), kept

    @staticmethod
    def _resolve(x):
        import ray

        return ray.get(x) if isinstance(x, ray.ObjectRef) else x

    def describe(self, sources):
        return self.block.describe([(i, self._resolve(d)) for i, d in sources])

    def load(self, sources, n_features):
        return self.block.load([(i, o, self._resolve(d), self._resolve(w))
                                for i, o, d, w in sources], n_features)

    def reread_open(self, sources, need=None, stage="reread"):
        """:meth:`RowBlock.reread_open` of the shards this block loaded, their ObjectRefs
        resolved here (each pulled to this node once, as :meth:`load` pulled it), those
        without a row for the blocks in ``need`` left alone."""
        b = self.block
        return b.reread_open([(i, o, self._resolve(d) if b.reread_wants(o, need) else None)
                              for i, o, d in sources], need, stage)

    def init_load(self, parts):
        """:meth:`RowBlock.init_load` of this block's parts of a warm start, each read from
        the object store here (the driver put each part once)."""
        return self.block.init_load([(o, self._resolve(d)) for o, d in parts])

    def call(self, step, *args):
        """``step(block, *args)``: a :class:`~logosp.grouping.row_block.RowBlock` method
        (pickled by reference: its module and name)."""
        return step(self.block, *args)


#: Words of Ray's messages for a worker its memory monitor killed (a kernel OOM kill looks
#: like any other SIGKILL to Ray: its message lists it among the possible causes, which must
#: not count).
_OOM = re.compile(r"NODE_OUT_OF_MEMORY|running low on memory|killed due to memory pressure")


class WaitClock:
    """How long the driver waits for the workers: ``factor`` times the longest wait measured
    so far in the fit (every attempt), and at least ``floor`` seconds.

    A stage's calls repeat (runs of rows, filter products, Lloyd steps), so a call that takes
    ``factor`` times longer than anything the fit has waited for is stuck (a deadlock, a
    stopped or swapping node), not slow. The first calls of a fit, with nothing measured yet,
    get ``floor``.

    Parameters
    ----------
    floor : float
        Seconds, the shortest timeout.
    factor : float
        Multiple of the longest wait so far.
    """

    def __init__(self, floor: float, factor: float):
        self.floor, self.factor = float(floor), float(factor)
        self.longest = 0.0

    def timeout(self, units: int = 1) -> float:
        """The timeout of a wait for ``units`` calls' worth of work (a block program's
        exchanges)."""
        return max(self.floor, self.factor * self.longest * units)

    def observe(self, seconds: float, units: int = 1) -> None:
        self.longest = max(self.longest, float(seconds) / units)

    def describe(self, timeout: float) -> str:
        return (f"did not answer within {timeout:.0f} s (timeout_factor={self.factor:g} x "
                f"the longest wait so far, {self.longest:.1f} s, at least timeout_floor="
                f"{self.floor:g} s)")


_POOL: dict = {}  # (Ray job, num_cpus, memory) -> idle actors, reused by the next fit
_PLACEMENT: dict = {}  # placement group id -> [group, its actors still running]
_ACTOR_GROUP: dict = {}  # actor id -> (its placement group's id, its bundle's index)
#: Seconds a failed wait gives the other workers' calls to end after the abort.
_DRAIN_S = 5.0


def release_idle_workers(keep=None) -> int:
    """End the idle grouping actors this process keeps for its next fit
    (``keep_workers=True``), except those of pool key ``keep``; returns how many ended.

    Idle actors hold the CPUs (and memory) of their placement groups: a fit that needs new
    actors of another size, or Ray tasks started after the fit, would otherwise wait for
    resources that nothing uses.
    """
    ended = 0
    for key in [k for k in _POOL if k != keep]:
        for actor in _POOL.pop(key):
            RayExecutor._end(actor)
            ended += 1
    return ended


class RayExecutor:
    """The :class:`~logosp.grouping.block_eigen.Executor` over Ray actors, one block each,
    with checkpoints (:meth:`snapshot`, :meth:`restore`) and lost
    workers replaced (:meth:`replace`).

    Every wait has a timeout (``clock``); a worker that dies or does not answer in time
    becomes a :class:`~logosp.exceptions.WorkerLostError` naming it and the stage
    (``stage``, set by the fit).

    Parameters
    ----------
    n_blocks : int
        Actors to start.
    dtype : str
        Precision of the blocks.
    num_cpus : float, default=1
        CPUs reserved per actor (its torch / faiss / BLAS threads: that, at least 1).
    memory : int, optional
        Bytes of memory reserved per actor (Ray's ``memory`` resource).
    start_timeout : float, default=120
        Seconds to wait for the actors to start (too few free CPUs: a clear error).
    reuse : bool, default=True
        Take idle actors left by an earlier executor of this driver (same resources) and leave
        them, emptied, for the next one (:meth:`release`): a segmentation round's fit then
        starts no processes.
    clock : WaitClock, optional
        The waits' timeouts (default: a floor of 300 s, 10 x the longest wait).
    checkpoint_dir : str or None, default="auto"
        Folder of each actor's node where its block's snapshots keep their arrays (a
        folder of this executor's own inside it, removed at the end): ``"auto"``, the
        node's temporary folder; None: the snapshots are kept whole in the object store.
    """

    def __init__(self, n_blocks: int, dtype: str = "float64", *, num_cpus: float = 1.0,
                 memory: int | None = None, start_timeout: float = 120.0, reuse: bool = True,
                 clock: WaitClock | None = None, checkpoint_dir: str | None = "auto"):
        import uuid

        import ray

        from logosp.utils.fs import ENV_VARS

        self._opts = {"num_cpus": num_cpus, "max_restarts": 0, "max_task_retries": 0}
        if memory:
            self._opts["memory"] = int(memory)
        # this driver's object-store endpoint and credentials, for the actors that read
        # s3:// or gs:// shards: a Ray session begun elsewhere (the user's own ray.init, or
        # a test's) does not pass them to its workers (merged into its runtime env)
        store_env = {k: os.environ[k] for k in ENV_VARS if k in os.environ}
        if store_env:
            self._opts["runtime_env"] = {"env_vars": store_env}
        self._threads = max(1, int(num_cpus))
        self._n_wanted = int(n_blocks)
        self._dtype = dtype
        self._start_timeout = float(start_timeout)
        self.clock = clock if clock is not None else WaitClock(300.0, 10.0)
        self.stage = "start"
        #: Per stage, the remote calls this driver made (one result object each) and the
        #: objects it put: its control-plane work, O(W) per exchange.
        self.driver_objects: dict[str, int] = {}
        self._key = (ray.get_runtime_context().get_job_id(), float(num_cpus), memory,
                     tuple(sorted(store_env.items())))
        self._reuse = reuse
        take = []
        if reuse:
            idle = _POOL.get(self._key, [])
            take, _POOL[self._key] = idle[:n_blocks], idle[n_blocks:]
        if len(take) < n_blocks:  # new actors: idle ones of other sizes give way
            release_idle_workers(keep=self._key if reuse else None)
        self.actors = take + self._new_actors(n_blocks - len(take))
        self._pending: list = []
        self._tag = 0
        self._ck_dir = None if checkpoint_dir is None else os.fspath(checkpoint_dir)
        self._ck_name = f"logosp-checkpoints-{uuid.uuid4().hex[:12]}"
        self._ck_number = 0
        self._ck_drop: list[int] = []  # snapshots let go of, their files removed next
        try:
            self.pids = ray.get([a.reset.remote(i, n_blocks, dtype)
                                 for i, a in enumerate(self.actors)], timeout=start_timeout)
            ray.get([a.set_peers.remote(self.actors) for a in self.actors],
                    timeout=start_timeout)
        except ray.exceptions.RayActorError:  # an idle actor died meanwhile: start afresh
            self.shutdown()
            self.__init__(n_blocks, dtype, num_cpus=num_cpus, memory=memory,
                          start_timeout=start_timeout, reuse=False, clock=clock,
                          checkpoint_dir=checkpoint_dir)
            return
        except ray.exceptions.GetTimeoutError:
            self.shutdown()
            raise self._start_error(n_blocks) from None

    def _new_actors(self, k: int, slots: list | None = None) -> list:
        """``k`` new actors, spread over the nodes: in a placement group of one bundle
        each (its CPUs and memory, reserved together) with the ``SPREAD`` strategy; with
        nothing to reserve (``num_cpus=0``, no memory: a bundle cannot be empty) by the
        ``SPREAD`` scheduling strategy alone.

        ``slots`` (from :meth:`_end` with ``keep_slot``), one per actor or None: the
        placement-group bundle a replaced actor held, which the new one takes over. Its
        reservation outlives the lost actor, so a new group beside it could not be placed
        on a cluster whose CPUs the fit's workers fill (Ray moves a bundle of a dead node
        to a live one itself)."""
        import ray
        from ray.util.placement_group import placement_group, remove_placement_group
        from ray.util.scheduling_strategies import PlacementGroupSchedulingStrategy

        if k == 0:
            return []
        # in order on the block's thread (max_concurrency 1), the exchange group beside it
        cls = ray.remote(**self._opts, concurrency_groups={"exchange": 1})(_BlockActor)
        bundle = {key: v for key, v in (("CPU", self._opts["num_cpus"]),
                                        ("memory", self._opts.get("memory", 0))) if v}
        if not bundle:
            return [cls.options(scheduling_strategy="SPREAD").remote(self._threads)
                    for _ in range(k)]
        slots = list(slots) if slots is not None else [None] * k
        fresh = [i for i, slot in enumerate(slots) if slot is None]
        if fresh:
            pg = placement_group([bundle] * len(fresh), strategy="SPREAD")
            try:
                ray.get(pg.ready(), timeout=self._start_timeout)
            except ray.exceptions.GetTimeoutError:
                remove_placement_group(pg)
                raise self._start_error(len(fresh)) from None
            _PLACEMENT[pg.id.hex()] = [pg, 0]
            for b, i in enumerate(fresh):
                slots[i] = (pg.id.hex(), b)
        actors = []
        for key, b in slots:
            a = cls.options(scheduling_strategy=PlacementGroupSchedulingStrategy(
                _PLACEMENT[key][0], placement_group_bundle_index=b)).remote(self._threads)
            _PLACEMENT[key][1] += 1
            _ACTOR_GROUP[a._actor_id.hex()] = (key, b)
            actors.append(a)
        return actors

    @staticmethod
    def _end(actor, keep_slot: bool = False):
        """Kill ``actor``; its placement group goes once none of its actors is left. With
        ``keep_slot``, its bundle stays reserved for a replacement: returns the slot for
        :meth:`_new_actors` (None for an actor outside a placement group)."""
        import ray
        from ray.util.placement_group import remove_placement_group

        with contextlib.suppress(ray.exceptions.RayError):  # already gone
            ray.kill(actor, no_restart=True)
        slot = _ACTOR_GROUP.pop(actor._actor_id.hex(), None)
        if slot is None:
            return None
        _PLACEMENT[slot[0]][1] -= 1
        if keep_slot:
            return slot
        if _PLACEMENT[slot[0]][1] == 0:
            remove_placement_group(_PLACEMENT.pop(slot[0])[0])
        return None

    def _start_error(self, n: int) -> ConfigError:
        import ray

        num_cpus = self._opts["num_cpus"]
        return ConfigError(
            f"num_workers={self._n_wanted}: could not start {n} workers of num_cpus="
            f"{num_cpus} within {self._start_timeout:.0f} s (the cluster has "
            f"{ray.cluster_resources().get('CPU', 0):g} CPUs, "
            f"{ray.available_resources().get('CPU', 0):g} free); lower num_workers or "
            "num_cpus_per_worker")

    @property
    def n_blocks(self) -> int:
        return len(self.actors)

    # -------------------------------------------------------------------------- waiting
    def _lost(self, workers, how: str, oom: bool = False) -> WorkerLostError:
        names = ", ".join(f"{w} (pid {self.pids[w]})" for w in workers)
        what = "worker" if len(workers) == 1 else "workers"
        return WorkerLostError(f"grouping {what} {names} {how} during stage {self.stage!r}",
                               workers, self.stage, oom)

    def _wait(self, refs: list, results: list | None = None, units: int = 1):
        """Wait for ``refs`` (one per worker, in block order) and the pipelined calls
        before them, at most ``clock.timeout(units)``; return the values of ``results``
        (default ``refs``).

        A failed call ends the wait at once: the other workers' exchanges are aborted (they
        would wait for a dead peer's payload) and the error says which worker was lost
        (dead, or not answering a ping) in which stage."""
        import ray

        tagged = self._pending + list(enumerate(refs))
        self._pending = []
        worker = {r: w for w, r in tagged}
        pending = [r for _, r in tagged]
        timeout = self.clock.timeout(units)
        t = time.perf_counter()
        try:
            while pending:
                left = timeout - (time.perf_counter() - t)
                if left <= 0:
                    late = sorted({worker[r] for r in pending})
                    raise self._lost(*self._culprits(late, self.clock.describe(timeout)))
                # all at once when nothing fails (one call per wait); a failure is looked
                # for in what is ready every second
                ready, pending = ray.wait(pending, num_returns=len(pending),
                                          timeout=min(left, 1.0), fetch_local=False)
                if pending and ready:
                    ray.get(ready, timeout=left)  # raises a failed call's error
            self.clock.observe(time.perf_counter() - t, units)
            return ray.get(refs if results is None else results, timeout=timeout)
        except WorkerLostError:
            self._abort_all([r for _, r in tagged])
            raise
        except Exception as exc:  # re-raised as the user-facing error
            self._abort_all([r for _, r in tagged])
            raise self._unwrap(exc) from None

    def _abort_all(self, refs: list = ()) -> None:
        """Abort every worker's exchange, then take the errors of the calls in ``refs``
        that the abort (or the loss) ended, for at most :data:`_DRAIN_S` seconds: an error
        nobody fetched is logged by Ray as an "Unhandled error" traceback per call, which
        would bury the one warning that says which worker was lost and what happens next.
        A call still running then (a stopped worker's) is left to :meth:`replace`."""
        # the aborts waited for too: one landing after the next reset would end the next
        # attempt's first exchange
        _drain(list(refs) + [a.abort.options(**_EXCHANGE).remote() for a in self.actors])

    def _culprits(self, suspects, how: str):
        """``(workers, how)`` for a wait that failed on ``suspects``: the workers that are
        dead or do not answer a ping (served by their exchange thread, so a live worker
        waiting in an exchange answers), else the suspects."""
        dead, silent = self.dead_workers()
        if dead:
            return dead, "died (ActorDiedError)"
        return (silent, how) if silent else (list(suspects), how)

    def _unwrap(self, exc):
        """The user-facing error inside a Ray error: a lost worker as WorkerLostError, our
        own errors (bad input on a worker) as they are."""
        import ray

        lost = (ray.exceptions.RayActorError, ray.exceptions.ObjectLostError,
                ray.exceptions.OutOfMemoryError)
        cause = getattr(exc, "cause", None)
        if isinstance(exc, ray.exceptions.RayTaskError) and cause is not None:
            if isinstance(cause, lost):
                return self._unwrap(cause)
            if isinstance(cause, WorkerLostError):  # a worker's exchange got no payload
                return self._lost(*self._culprits(
                    cause.workers, f"sent no payload to its peers in time ({cause})"))
            if isinstance(cause, (LogospError, ValueError, OSError, MemoryError)):
                return cause
        if isinstance(exc, ray.exceptions.GetTimeoutError):
            return self._lost(*self._culprits(range(self.n_blocks),
                                              self.clock.describe(self.clock.timeout())))
        if not isinstance(exc, lost):
            return exc
        oom = isinstance(exc, ray.exceptions.OutOfMemoryError) or bool(_OOM.search(str(exc)))
        aid = getattr(exc, "actor_id", None)
        workers = [i for i, a in enumerate(self.actors) if aid and a._actor_id.hex() == aid]
        if not workers:
            workers = self.dead_workers()[0] or list(range(self.n_blocks))
        if oom:
            return self._lost(workers, "was killed for its memory use (Ray's memory "
                                       "monitor: its node ran low on memory)", oom=True)
        return self._lost(workers, f"died ({type(exc).__name__})")

    def dead_workers(self) -> tuple[list[int], list[int]]:
        """``(dead, silent)``: the workers Ray reports dead, and those that do not answer
        a ping (stopped, or their node swapping) within the wait timeout (5 to 30 s: a
        live worker's exchange thread answers at once, even while it computes)."""
        import ray

        timeout = min(30.0, max(5.0, self.clock.timeout()))
        refs = [a.ping.options(**_EXCHANGE).remote() for a in self.actors]
        ready, _ = ray.wait(refs, num_returns=len(refs), timeout=timeout)
        ready = set(ready)
        dead, silent = [], []
        for i, r in enumerate(refs):
            if r not in ready:
                silent.append(i)
                continue
            try:
                ray.get(r)
            except ray.exceptions.RayActorError:
                dead.append(i)
        return dead, silent

    # ---------------------------------------------------------------------------- calls
    def call(self, step: BlockStep, *args, wait: bool = True) -> list:
        import ray

        # one store object per large argument, not one per actor
        args = tuple(ray.put(a) if isinstance(a, np.ndarray) and a.nbytes > 1 << 16 else a
                     for a in args)
        refs = [a.call.remote(step, *args) for a in self.actors]
        self._count(len(refs) + sum(isinstance(a, ray.ObjectRef) for a in args))
        if not wait:
            self._pending.extend(enumerate(refs))
            return refs
        return self._wait(refs)

    def call_each(self, step: BlockStep, args_list) -> list:
        # the shard readers get the shards' ObjectRefs, which the actor resolves itself
        if step is RowBlock.describe:
            refs = [a.describe.remote(*args) for a, args in zip(self.actors, args_list)]
        elif step is RowBlock.load:
            refs = [a.load.remote(*args) for a, args in zip(self.actors, args_list)]
        elif step is RowBlock.init_load:
            refs = [a.init_load.remote(*args) for a, args in zip(self.actors, args_list)]
        elif step is RowBlock.reread_open:
            refs = [a.reread_open.remote(*args) for a, args in zip(self.actors, args_list)]
        else:
            refs = [a.call.remote(step, *args) for a, args in zip(self.actors, args_list)]
        self._count(len(refs))
        return self._wait(refs)

    def _count(self, n: int) -> None:
        self.driver_objects[self.stage] = self.driver_objects.get(self.stage, 0) + n

    def _tags(self, n: int) -> int:
        """The first of ``n`` fresh exchange tags."""
        tag = self._tag
        self._tag += n
        return tag

    def route(self, send: BlockStep, send_args: tuple, recv: BlockStep, recv_args: tuple,
              send_each=None, wait: bool = True) -> list:
        # one call per actor: the payloads go from actor to actor (RowBlock's *_send
        # lists), never through the driver, which owns only these W results
        tag, timeout = self._tags(1), self.clock.timeout()
        refs = [a.exchange.remote(tag, timeout, send,
                                  (*send_args, *(send_each[i] if send_each else ())),
                                  recv, recv_args)
                for i, a in enumerate(self.actors)]
        self._count(len(refs))
        if not wait:
            # the driver does not wait between chained exchanges (a filter's products):
            # the actors run them back to back as the payloads arrive
            self._pending.extend(enumerate(refs))
            return refs
        return self._wait(refs)

    def run(self, program: BlockProgram, *args, exchanges: int = 1) -> list:
        import ray

        # one call per actor for the whole program: its exchanges go from actor to actor
        # (each waits at most one call's timeout there), the driver waits for the results
        # allowing for the number of exchanges
        args = tuple(ray.put(a) if isinstance(a, np.ndarray) and a.nbytes > 1 << 16 else a
                     for a in args)
        tag, timeout = self._tags(1), self.clock.timeout()
        refs = [a.run.remote(tag, timeout, program, args) for a in self.actors]
        self._count(len(refs) + sum(isinstance(a, ray.ObjectRef) for a in args))
        return self._wait(refs, units=max(1, int(exchanges)))

    # ------------------------------------------------------------- checkpoints, recovery
    def snapshot(self, exclude: tuple = ()) -> list:
        """Each block's state (:meth:`RowBlock.state`) as an object in its node's store,
        owned by the driver, its arrays in a file of the node's disk (``checkpoint_dir``;
        :meth:`_BlockActor.snapshot`); the refs, once every block has made its own."""
        where = None
        if self._ck_dir is not None:
            self._ck_number += 1
            where = (self._ck_dir, self._ck_name, self._ck_number, tuple(self._ck_drop))
            self._ck_drop = []
        refs = [a.snapshot.options(num_returns=2).remote(tuple(exclude), where)
                for a in self.actors]
        done = [r[1] for r in refs]  # waited for and fetched instead of the states
        self._wait(done)
        return _Snapshot([r[0] for r in refs], None if where is None else self._ck_number)

    def let_go(self, snapshot) -> None:
        """``snapshot`` (of :meth:`snapshot`) is no longer needed: its files are removed by
        the next snapshot (or the blocks' reset at the end)."""
        number = getattr(snapshot, "number", None)
        if number is not None:
            self._ck_drop.append(number)

    def restore(self, rows: list, rest: list | None) -> list:
        """Every block from a :meth:`snapshot` (``rows``, updated by ``rest``); the rows'
        features kept by the actors that have them (:meth:`_BlockActor.restore`); the
        others' read again by route when a stage needs them. Returns, per block, whether
        it kept its features."""
        # boxed, so that Ray does not resolve them: a state lost with its node's object
        # store is then the actor's CheckpointLostError (the fit starts again), not a lost
        # dependency (a lost worker again, at every retry)
        refs = [a.restore.remote([rows[i]], None if rest is None else [rest[i]])
                for i, a in enumerate(self.actors)]
        got = self._wait(refs)
        self.pids = [pid for pid, _ in got]
        return [kept for _, kept in got]

    def reset_blocks(self) -> None:
        """Every block fresh and empty (a fit restarted from its start)."""
        refs = [a.reset.remote(i, self.n_blocks, self._dtype)
                for i, a in enumerate(self.actors)]
        self.pids = self._wait(refs)

    def replace(self, workers) -> None:
        """End ``workers`` (dead or stuck) and any other that no longer answers; start new
        ones in their places (empty blocks: :meth:`restore` or :meth:`reset_blocks` next)."""
        import ray

        self._pending = []
        slots = {}
        for w in workers:  # first: the others' pings below need not wait for these
            slots[w] = self._end(self.actors[w], keep_slot=True)
        dead, silent = self.dead_workers()
        gone = sorted(set(workers) | set(dead) | set(silent))
        for w in sorted(set(gone) - set(workers)):
            slots[w] = self._end(self.actors[w], keep_slot=True)
        for w, a in zip(gone, self._new_actors(len(gone), [slots[w] for w in gone])):
            self.actors[w] = a
        try:
            pids = ray.get([self.actors[w].reset.remote(w, self.n_blocks, self._dtype)
                            for w in gone], timeout=self._start_timeout)
        except ray.exceptions.GetTimeoutError:
            raise self._start_error(len(gone)) from None
        for w, pid in zip(gone, pids):
            self.pids[w] = pid
        # every actor learns the new peers (the others' exchanges were aborted)
        self._wait([a.set_peers.remote(self.actors) for a in self.actors])

    def release(self) -> None:
        """Empty the actors and keep them for the next executor (``reuse``), else end them."""
        import ray

        if not self._reuse:
            return self.shutdown()
        try:
            ray.get([a.reset.remote(None, 0, "float64") for a in self.actors], timeout=60)
        except Exception:  # one is gone or stuck: end them all
            return self.shutdown()
        _POOL.setdefault(self._key, []).extend(self.actors)
        self.actors = []

    def shutdown(self) -> None:
        """End the actors (and their placement groups), their checkpoint files removed
        first by those that answer (a lost worker's are removed here when its node's
        temporary folder is this one's)."""
        import shutil

        actors = getattr(self, "actors", [])
        if actors and getattr(self, "_ck_dir", None) is not None:
            _drain([a.reset.remote(None, 0, "float64") for a in actors])
            shutil.rmtree(_checkpoint_root(self._ck_dir, self._ck_name), ignore_errors=True)
        for a in actors:
            self._end(a)
        self.actors = []


def _drain(refs: list) -> None:
    """Wait at most :data:`_DRAIN_S` seconds for ``refs`` and take the results (errors
    included) of those done: an error nobody fetched is logged by Ray as an "Unhandled
    error" traceback; a call still running then (a stopped worker's) is left."""
    import ray

    if not refs:
        return
    ready, _ = ray.wait(refs, num_returns=len(refs), timeout=_DRAIN_S, fetch_local=False)
    for r in ready:
        with contextlib.suppress(Exception):
            ray.get(r, timeout=_DRAIN_S)


def _fetch_checkpoint(boxed):
    """The checkpoint state in a one-ref list (of :meth:`RayExecutor.restore`); None as is.

    Raises
    ------
    CheckpointLostError
        The object is gone (``ObjectLostError``: the node that held it, or its owner, died).
    """
    import ray

    if boxed is None:
        return None
    (ref,) = boxed
    try:
        return ray.get(ref)
    except ray.exceptions.ObjectLostError as exc:
        raise CheckpointLostError(
            f"checkpoint object {ref.hex()[:16]}: lost from the object store "
            f"({type(exc).__name__}: the node that held it, or its owner, is gone)") from None


def _checkpoint_root(folder: str, name: str) -> str:
    """The folder of fit ``name``'s checkpoint files in ``checkpoint_dir`` ``folder`` on
    this node (``"auto"``: its temporary folder)."""
    import tempfile

    return os.path.join(tempfile.gettempdir() if folder == "auto" else os.fspath(folder),
                        name)


def _checkpoint_dir(folder):
    """``checkpoint_dir`` as the workers take it: a path made absolute here (a relative
    one would name another folder in each worker's working directory), ``"auto"`` and None
    as they are."""
    if folder is None or folder == "auto":
        return folder
    return os.path.abspath(os.path.expanduser(os.fspath(folder)))


class _Snapshot(list):
    """The refs of one :meth:`RayExecutor.snapshot`, one per block, and its ``number``
    (None: kept whole in the object store)."""

    def __init__(self, refs, number):
        super().__init__(refs)
        self.number = number


def _dask_shards(arr) -> list:
    """The chunks of a 2-d dask array (rows), computed by Dask on Ray
    (:func:`ray.util.dask.ray_dask_get`): each chunk is a Ray task's result, kept in the
    object store of the node that computed it (read it, for a store's per-scene chunks),
    never gathered on the driver. Chunks of no rows are left out."""
    from ray.util.dask import ray_dask_get

    if arr.ndim != 2:
        raise InputError(f"shards: a dask array of {arr.ndim} dimension(s); give a 2-d "
                         "(rows x features) array")
    if arr.numblocks[1] > 1:  # a shard holds whole rows
        arr = arr.rechunk({1: -1})
    keys = [row[0] for row, n in zip(arr.__dask_keys__(), arr.chunks[0]) if n > 0]
    if not keys:
        raise InputError("shards: the dask array has no rows; give at least one row")
    # the chunk tasks reserve no CPU: reading is I/O, and the grouping's actors, started
    # before the workers fetch the chunks, may hold every CPU of the cluster
    return list(ray_dask_get(arr.__dask_graph__(), keys, ray_persist=True,
                             ray_remote_args={"num_cpus": 0}))


def _shard_list(shards):
    import ray

    if hasattr(shards, "__dask_graph__"):
        return _dask_shards(shards)
    if isinstance(shards, (np.ndarray, str, os.PathLike, ray.ObjectRef)):
        shards = [shards]
    if not isinstance(shards, (list, tuple)):
        try:
            shards = list(shards)
        except TypeError:
            raise InputError(
                f"shards: expected a list of .npy paths or URIs, arrays or Ray ObjectRefs, got "
                f"{type(shards).__name__}") from None
    if len(shards) == 0:
        raise InputError("shards: the list is empty; give at least one shard of features")
    return list(shards)


def _assign(sizes: list[int], n_workers: int) -> list[list[int]]:
    """Shards to workers, largest first to the least loaded (input order kept per worker)."""
    load = [0] * n_workers
    out: list[list[int]] = [[] for _ in range(n_workers)]
    for i in sorted(range(len(sizes)), key=lambda i: -sizes[i]):
        w = int(np.argmin(load))
        out[w].append(i)
        load[w] += sizes[i]
    return [sorted(o) for o in out]


def _warm_parts(init, offsets: np.ndarray, assignment: list):
    """A warm start checked as ``GFTGrouper.fit`` checks ``init_eigenvectors``, cut into the
    shards' row ranges: each range as float64, put in the object store once and given to
    the worker that reads that shard (:class:`~logosp.grouping.block_gft.WarmStart`). The
    whole block is never copied here (a memory map is read a shard's rows at a time).

    Parameters
    ----------
    init : array-like of shape (n_samples, k)
    offsets : ndarray of shape (n_shards + 1,), int64
        First row of each shard, and the rows in all.
    assignment : list of lists of int
        Per worker, the shards it reads.
    """
    import ray

    from logosp.grouping.block_gft import WarmStart

    if not hasattr(init, "shape") or not hasattr(init, "__getitem__"):
        init = np.asarray(init, dtype=np.float64)
    S = int(offsets[-1])
    check_init_shape(init.shape, S)
    refs = {}
    for i in range(offsets.size - 1):
        a, b = int(offsets[i]), int(offsets[i + 1])
        rows = np.ascontiguousarray(np.asarray(init[a:b], dtype=np.float64))
        check_init_finite(rows)
        refs[i] = ray.put(rows)
        del rows
    parts = [[(int(offsets[i]), int(offsets[i + 1] - offsets[i]), refs[i]) for i in shards]
             for shards in assignment]
    return WarmStart(parts, int(init.shape[1]))


#: Fitted attributes taken as they are from :func:`~logosp.grouping.block_gft.fit_blocks`'s
#: result: attribute -> key.
_RESULT_ATTRS = {
    "labels_": "labels", "graph_labels_": "graph_labels", "cluster_centers_": "cluster_centers",
    "eigenvalues_": "eigenvalues", "pattern_groups_": "pattern_groups",
    "n_patterns_": "n_patterns", "captured_energy_": "captured_energy",
    "n_graph_components_": "n_components", "knn_method_": "knn_method",
    "knn_recall_": "knn_recall", "cut_edge_share_": "cut_edge_share",
    "eigensolver_": "eigensolver", "placement_": "block_rows", "graph_nnz_": "graph_nnz",
    "halo_rows_": "halo_rows", "lloyd_iterations_": "lloyd_iterations",
    "worker_stats_": "blocks", "eigenvectors_": "eigenvectors",
}


class DistributedGFTGrouper(ClusterMixin, TransformerMixin, BaseEstimator):
    """The sparse GFT grouper (``GFTGrouper(affinity="knn")``) with its rows on Ray workers.

    Every array with one row per superpoint (features, kNN lists, graph rows, eigensolver
    basis, embedding, labels during the fit) lives in ``num_workers`` Ray actors, one row block
    each; the driver holds only reductions (d x d PCA statistics, b x b Gram matrices,
    n_patterns x d frequency features, centroids), bounded samples (quantizer training, K-means
    seeding) and the final labels. See :mod:`logosp.grouping.block_gft` for the stages and
    :mod:`logosp.grouping.block_eigen` for the eigensolver.

    Parameters
    ----------
    n_classes, n_groups, n_neighbors, gamma, n_patterns, pattern_weighting, index, reduce_dim,
    dtype, n_init, tol, max_iter, keep_eigenvectors, random_state, verbose
        As :class:`~logosp.grouping.GFTGrouper` with ``affinity="knn"``. ``index``: ``"auto"``
        (exact up to ``exact_max`` rows, IVF beyond), ``"exact"``, ``"flat"`` (exact) or
        ``"ivf"``. ``n_patterns``: an int or ``"auto"`` (:func:`~logosp.grouping.auto_n_patterns` of
        the rows, as ``GFTGrouper``).
        ``tol`` and ``max_iter``: see ``solver``. ``keep_eigenvectors`` defaults to False
        here: the patterns (S x n_patterns) are gathered on the driver only when asked for.
    solver : {"chebyshev", "subspace"}, default="chebyshev"
        ``"chebyshev"``: Lanczos behind a Chebyshev filter, the method of
        ``GFTGrouper(solver="chebyshev")``, its basis in the workers' row blocks
        (:func:`~logosp.grouping.block_eigen.filtered_lanczos_eigenpairs`); ``tol`` is its
        relative tolerance (as ``GFTGrouper``'s), ``max_iter`` its restarts per cutoff.
        ``"subspace"``: Chebyshev-filtered subspace iteration
        (:func:`~logosp.grouping.block_eigen.chebyshev_eigenpairs`), every basis column moved
        at every product; ``tol`` the residual norm of each wanted pair, ``max_iter`` its
        outer iterations (default 100).
    num_workers : int, default=2
        Ray actors (row blocks).
    num_cpus_per_worker : float, default=1
        CPUs reserved per actor (and its threads, at least one). 0 reserves none: the
        actors start whatever the cluster's free CPUs (more workers than cores on a test
        machine), each running one thread.
    memory_per_worker : int, optional
        Bytes reserved per actor (Ray's ``memory`` resource; the scheduler's bound).
    address : str, optional
        Ray cluster to join; default ``$RAY_ADDRESS``, else a local instance is started.
    nprobe, n_candidates, exact_max
        kNN search settings (:func:`~logosp.grouping.build_knn_index`).
    kmeans_sample : int, default=100000
        Embedding rows (about) the K-means seeding is fitted on, on the driver.
    recall_sample : int, default=500
        Rows (about) whose neighbour lists are checked against exact search (0: skip);
        ``knn_recall_`` is their mean recall@k, within about ``0.5 / sqrt(recall_sample)``
        (one standard error) of the whole graph's. The check's exact search costs
        ``recall_sample x n_samples x n_features`` multiply-adds over the workers (13 s of a
        240 s fit for 1,000 rows at 1M x 384 on 2 workers, ``benchmarks/README.md``).
    max_retries : int, default=1
        Times a fit resumes after a worker dies or stops answering: the lost worker is
        replaced and every block restored from the last completed stage (the placed rows'
        numbers, kNN lists, graph, eigenvectors or K-means labels: ``checkpoint_dir``;
        :class:`~logosp.grouping.block_gft.Checkpoint`; the new worker reads its rows'
        features again from the shards), then the fit goes on from there (from the start
        when a checkpoint is lost with its node: a warning says so).
        Then, or at once for a worker killed for its memory use (the same memory would fail
        again), :class:`~logosp.exceptions.WorkerLostError` naming the worker and stage.
    checkpoint_dir : str or None, default="auto"
        Where each worker keeps its block's checkpoints: a folder on its node's disk
        (``"auto"``: the node's temporary folder, ``tempfile.gettempdir()`` there; the
        fit's files go in a folder of their own, removed when it ends), the small rest in
        the object store. None: all of them in the object store, shared memory that each
        worker maps and that counts in its resident memory (1.7 GiB a worker at 4M x 384
        on 2 workers, ``benchmarks/README.md``). A file is on one node's disk: a worker
        replaced on another node (its node lost) cannot read it, and the fit starts again
        from the beginning; a folder every node shares (a network file system) lifts that.
        A lost node takes its object store along, and with it the checkpoints' objects
        there (either way): the fit starts again from the beginning too.
    timeout_floor : float, default=300
        Seconds, the shortest a wait for the workers may last before the workers that have
        not answered count as lost.
    timeout_factor : float, default=10
        A wait's timeout is this multiple of the longest wait measured so far in the fit,
        at least ``timeout_floor`` (:class:`WaitClock`).
    keep_workers : bool, default=True
        Leave the (emptied) actors running for the next fit in this driver instead of
        starting new ones each time.
    callback : callable, optional
        ``callback(stage, info)`` on the driver after each stage and each eigensolver
        iteration; ``info["worker_pids"]`` lists the workers' process ids,
        ``info["driver_objects"]`` the counts of ``driver_objects_`` so far.

    Attributes
    ----------
    labels_ : ndarray of shape (n_samples,), int64
        In the order of the shards' rows.
    cluster_centers_ : ndarray of shape (n_classes, n_features), float32
    eigenvalues_ : ndarray of shape (n_patterns_,), float64
    eigenvectors_ : ndarray of shape (n_samples, n_patterns_) or None
        The patterns, in the order of the shards' rows, in ``dtype`` (None unless
        ``keep_eigenvectors``): the next round's ``init_eigenvectors``.
    pattern_groups_ : ndarray of shape (n_patterns_,), int64
    n_patterns_ : int
    captured_energy_ : float
    graph_labels_ : ndarray of shape (n_samples,), int64
        K-means classes before the cosine relabelling.
    n_graph_components_ : int
    solver_ : str
        ``"chebyshev"`` or ``"subspace"``: the solver that produced the patterns (the
        subspace iteration also when the filtered Lanczos found no working cutoff).
    knn_method_ : str
    knn_recall_ : float or None
        recall@n_neighbors of the kNN lists against exact search on a sample.
    cut_edge_share_ : float
        Share of graph entries whose column lives on another worker.
    eigensolver_ : dict
        ``solver``, ``iterations`` (restarts, or outer iterations of the subspace
        iteration), ``products`` (in vectors for the filtered Lanczos, in blocks for the
        subspace iteration), ``max_residual`` (``||M u - mu u||``); the filtered Lanczos
        adds ``lanczos_steps``, ``cutoff``, ``degree`` and ``attempts`` (warm-started, also
        ``warm_columns``), the subspace iteration ``block``.
    worker_stats_ : list of dict
        Per worker: pid, rows, peak RSS (GiB), bytes sent per stage (``sent_bytes``), bytes
        of shard rows read per stage (``read_bytes``: ``load``, ``reread`` (each shard
        once over all workers), ``restore``).
    driver_peak_rss_gib_ : float
        Peak RSS of the driver process after the fit.
    fit_attempts_ : int
        1, plus one per resume after a lost worker.
    driver_objects_ : dict of str to int
        Per stage, the Ray objects the driver created (one result per remote call, and the
        arguments it put): the exchanges' payloads go actor to actor, and a restart cycle of
        the eigensolver (tens of Lanczos steps) costs the driver O(num_workers) objects.
    resumed_from_ : list of str or None
        Per resume, the last stage completed before it (None: from the start).
    timings_ : dict of str to float
    n_features_in_ : int

    Examples
    --------
    >>> from logosp.distributed import DistributedGFTGrouper  # doctest: +SKIP
    >>> g = DistributedGFTGrouper(n_classes=20, n_groups=50, num_workers=2).fit(paths)  # doctest: +SKIP
    """

    #: GFTGrouper's constraint table for the parameters both have, narrowed where the row
    #: blocks offer less (``n_patterns``: no energy rule, which needs every eigenpair;
    #: ``index``: no HNSW; ``solver``: the two block solvers), then this grouper's own.
    _parameter_constraints: dict = {
        **{k: GFTGrouper._parameter_constraints[k] for k in (
            "n_classes", "n_groups", "n_neighbors", "gamma")},
        "n_patterns": [Interval(numbers.Integral, 1, None, closed="left"),
                       Options({"auto"})],
        "pattern_weighting": GFTGrouper._parameter_constraints["pattern_weighting"],
        "index": [Options({"auto", "exact", "flat", "ivf"})],
        **{k: GFTGrouper._parameter_constraints[k] for k in (
            "reduce_dim", "dtype", "n_init", "tol")},
        "solver": [Options({"chebyshev", "subspace"})],
        **{k: GFTGrouper._parameter_constraints[k] for k in (
            "max_iter", "keep_eigenvectors", "random_state", "verbose")},
        "num_workers": [Interval(numbers.Integral, 1, None, closed="left")],
        "num_cpus_per_worker": [Interval(numbers.Real, 0, None, closed="left")],
        "memory_per_worker": [None, Interval(numbers.Integral, 1, None, closed="left")],
        "address": [None, str],
        "nprobe": [Interval(numbers.Integral, 1, None, closed="left")],
        "n_candidates": [None, Interval(numbers.Integral, 1, None, closed="left")],
        "exact_max": [Interval(numbers.Integral, 0, None, closed="left")],
        "kmeans_sample": [Interval(numbers.Integral, 1, None, closed="left")],
        "recall_sample": [Interval(numbers.Integral, 0, None, closed="left")],
        "max_retries": [Interval(numbers.Integral, 0, None, closed="left")],
        "checkpoint_dir": [None, Options({"auto"}), str, os.PathLike],
        "timeout_floor": [Interval(numbers.Real, 0, None, closed="neither")],
        "timeout_factor": [Interval(numbers.Real, 1, None, closed="left")],
        "keep_workers": ["boolean"],
        "callback": [None, callable],
    }

    def __init__(self, n_classes=20, n_groups=50, *, n_neighbors=10, gamma=1 / 384,
                 n_patterns="auto", pattern_weighting="auto", index="auto", reduce_dim="auto",
                 dtype="float64", n_init=10, tol=1e-6, solver="chebyshev", max_iter=None,
                 keep_eigenvectors=False, random_state=0,
                 verbose=False, num_workers=2, num_cpus_per_worker=1, memory_per_worker=None,
                 address=None, nprobe=8, n_candidates=None, exact_max=50_000,
                 kmeans_sample=100_000, recall_sample=500, max_retries=1,
                 checkpoint_dir="auto", timeout_floor=300.0, timeout_factor=10.0,
                 keep_workers=True, callback=None):
        self.n_classes = n_classes
        self.n_groups = n_groups
        self.n_neighbors = n_neighbors
        self.gamma = gamma
        self.n_patterns = n_patterns
        self.pattern_weighting = pattern_weighting
        self.index = index
        self.reduce_dim = reduce_dim
        self.dtype = dtype
        self.n_init = n_init
        self.tol = tol
        self.solver = solver
        self.max_iter = max_iter
        self.keep_eigenvectors = keep_eigenvectors
        self.random_state = random_state
        self.verbose = verbose
        self.num_workers = num_workers
        self.num_cpus_per_worker = num_cpus_per_worker
        self.memory_per_worker = memory_per_worker
        self.address = address
        self.nprobe = nprobe
        self.n_candidates = n_candidates
        self.exact_max = exact_max
        self.kmeans_sample = kmeans_sample
        self.recall_sample = recall_sample
        self.max_retries = max_retries
        self.checkpoint_dir = checkpoint_dir
        self.timeout_floor = timeout_floor
        self.timeout_factor = timeout_factor
        self.keep_workers = keep_workers
        self.callback = callback

    def _validate(self):
        # GFTGrouper's own checks and error type: both groupers reject a bad parameter
        # alike (scikit-learn's wording, a ValueError and a TypeError)
        validate_parameters(self._parameter_constraints, self.get_params(deep=False),
                            type(self).__name__, GrouperParameterError)
        if self.checkpoint_dir is not None and is_uri(self.checkpoint_dir):
            raise GrouperParameterError(
                f"checkpoint_dir={self.checkpoint_dir!r}: a folder on each worker node's "
                "disk, not an object-store URI; give a local folder, 'auto' (the node's "
                "temporary folder) or None (Ray's object store)")
        n_patterns = self.n_patterns  # "auto": resolved once the workers know S
        check_groups_fit_patterns(self.n_groups, n_patterns)
        weighting = resolve_weighting(self.pattern_weighting, n_patterns)
        return (n_patterns if n_patterns == "auto" else int(n_patterns)), weighting

    # ------------------------------------------------------------------------------ fitting
    def fit(self, shards, y=None, sample_weight=None, init_eigenvectors=None):
        """Group the rows of all shards.

        Parameters
        ----------
        shards : list of str, os.PathLike, ndarray or ray.ObjectRef, or a dask array
            Feature blocks of shape (rows_i, n_features), float16/32/64: ``.npy`` paths
            (read memory-mapped by the workers; the path must be visible to them), ``.npy``
            objects on an object store (``s3://`` or ``gs://`` URIs or
            :class:`~logosp.utils.fs.RemotePath`: each worker reads the ones it needs, a
            whole object at a time, with this driver's ``AWS_*`` / Google settings), arrays
            (put in the object store once) or ObjectRefs of arrays already there. A single
            array or path is one shard. A 2-d dask array (``SceneStore.dask_array``: one
            chunk per scene) is computed by Dask on Ray, each chunk on a Ray worker and kept
            in its node's object store, and its row chunks are the shards (chunks without
            rows left out; ``sample_weight`` then one array per remaining chunk). Rows are
            normalised on the workers. The shards must stay readable and unchanged until the
            fit returns: no worker holds its rows' features through the graph and the
            eigensolver (the longest stage; neither reads them); they are read again from
            the shards after it, and a replacement worker reads its rows from them (a shard
            of another shape raises :class:`~logosp.exceptions.CorruptFileError`).
        y : ignored
        sample_weight : list of array-like, optional
            Per shard, one weight per row (superpoint sizes).
        init_eigenvectors : array-like of shape (n_samples, k), optional
            Warm start of the eigensolver, as ``GFTGrouper.fit``'s (checked alike):
            approximate patterns of the shards' rows (in their order), typically the previous
            round's ``eigenvectors_`` carried over with
            :func:`~logosp.grouping.transfer_eigenvectors` (rows with nothing to carry over
            may be zero). It is cut into the shards' row ranges, each put in the object store
            once and read by the worker that reads the shard, and every row then goes to the
            worker that owns it; the filtered Lanczos (``solver="chebyshev"``) starts from
            their sum, its cutoff the cold one, as ``GFTGrouper(solver="chebyshev")``; the
            subspace iteration ignores it. The result does not depend on it beyond ``tol``.

        Returns
        -------
        self
        """
        import ray

        from logosp.distributed.scenes import init_ray
        from logosp.grouping.block_gft import Checkpoint, fit_blocks

        n_patterns, weighting = self._validate()
        t0 = time.perf_counter()
        if hasattr(shards, "__dask_graph__"):  # its chunks are computed on the cluster
            init_ray(self.address)
        shards = _shard_list(shards)
        if sample_weight is not None:
            if len(sample_weight) != len(shards):
                raise InputError(
                    f"sample_weight: {len(sample_weight)} arrays for {len(shards)} shards; give "
                    "one weight array per shard")
        if isinstance(self.random_state, numbers.Integral):
            seed = int(self.random_state)
        else:
            seed = int(check_random_state(self.random_state).integers(2**31 - 1))
        init_ray(self.address)
        refs = [ray.put(np.asarray(s)) if not isinstance(s, (str, os.PathLike, ray.ObjectRef))
                else s for s in shards]
        clock = WaitClock(self.timeout_floor, self.timeout_factor)
        ts = time.perf_counter()
        ex = RayExecutor(self.num_workers, self.dtype, num_cpus=self.num_cpus_per_worker,
                         memory=self.memory_per_worker, reuse=self.keep_workers, clock=clock,
                         checkpoint_dir=_checkpoint_dir(self.checkpoint_dir))
        start_s = time.perf_counter() - ts
        ck = Checkpoint()
        attempts, resumed, lost = 1, [], None
        while True:
            try:
                if lost is not None:  # the lost workers replaced, every block as it was
                    ex.replace(lost.workers)
                    kept = None
                    if ck.rows is not None:
                        try:
                            kept = ex.restore(ck.rows, ck.blocks)
                        except CheckpointLostError as gone:
                            warnings.warn(f"{gone}; the fit starts again from the beginning "
                                          "instead of resuming", RuntimeWarning, stacklevel=2)
                            ck.forget(ex)
                            resumed[-1] = None
                    if kept is not None:
                        log.info("DistributedGFT: rows kept by blocks %s, read again from "
                                 "the shards for blocks %s by the blocks that loaded them",
                                 [w for w, k in enumerate(kept) if k],
                                 [w for w, k in enumerate(kept) if not k])
                    else:
                        ex.reset_blocks()
                    lost = None
                res = self._fit_once(ex, refs, sample_weight, n_patterns, weighting, seed,
                                     fit_blocks, ck, init_eigenvectors)
                ex.release()
                break
            except WorkerLostError as exc:
                if exc.out_of_memory or attempts > self.max_retries:
                    ex.shutdown()
                    raise WorkerLostError(f"{exc}; {self._lost_advice(exc, attempts)}",
                                          exc.workers, exc.stage, exc.out_of_memory) from None
                lost = exc
                attempts += 1
                resumed.append(ck.stage)
                warnings.warn(f"{exc}; replacing the lost worker(s) and resuming "
                              + (f"after stage {ck.stage!r}" if ck.stage else "from the start")
                              + f" (attempt {attempts})", RuntimeWarning, stacklevel=2)
            except BaseException:
                ex.release()  # bad input: the workers are fine, keep them
                raise
        for attr, key in _RESULT_ATTRS.items():
            setattr(self, attr, res[key])
        self.solver_ = res["eigensolver"]["solver"]
        self.n_iter_ = res["eigensolver"]["iterations"]
        self.knn_stats_ = {"remote_queries": res["knn_remote_queries"],
                           "rows_asked_elsewhere": res["knn_rows_asked_elsewhere"]}
        self.fit_attempts_ = attempts
        self.driver_objects_ = dict(ex.driver_objects)
        self.resumed_from_ = resumed or None
        self.timings_ = {"start_workers": start_s, "validate": res["validate_s"],
                         **res["timings"]}
        self.timings_["total"] = time.perf_counter() - t0
        self.n_features_in_ = res["n_features"]
        self.driver_peak_rss_gib_ = peak_rss_gib()
        return self

    def _lost_advice(self, exc: WorkerLostError, attempts: int) -> str:
        """What to do about a lost worker the fit gives up on (no labels were made)."""
        if exc.out_of_memory:
            return ("no labels were produced: give each worker more memory (more workers: "
                    f"num_workers={self.num_workers}, fewer rows each; memory_per_worker="
                    f"{self.memory_per_worker} reserves memory so Ray places fewer workers "
                    "per node) or lower n_patterns / kmeans_sample")
        return (f"no labels were produced after {attempts} attempt(s) (max_retries="
                f"{self.max_retries}: raise it to resume from the last completed stage; "
                "a worker stuck rather than dead: raise timeout_floor / timeout_factor)")

    def _fit_once(self, ex, refs, sample_weight, n_patterns, weighting, seed, fit_blocks,
                  ck, init_eigenvectors=None):
        t = time.perf_counter()
        W = ex.n_blocks
        # shapes first (headers only), to check the shards the way GFTGrouper checks X
        spread = [[(i, refs[i]) for i in range(w, len(refs), W)] for w in range(W)]
        shapes = {}
        for part in ex.call_each(RowBlock.describe, [(s,) for s in spread]):
            for i, shape, _ in part:
                shapes[i] = shape
        d = shapes[0][1]
        for i in range(len(refs)):
            rows, width = shapes[i]
            if rows == 0:
                raise InputError(
                    f"shards[{i}]: has 0 sample(s), at least 1 are needed; drop empty shards "
                    "(e.g. scenes without superpoints) before grouping")
            if width != d:
                raise InputError(
                    f"shards[{i}] has {width} features, but shards[0] has {d}; every shard "
                    "must have the same number of features")
        sizes = [shapes[i][0] for i in range(len(refs))]
        offsets = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
        weights = [None] * len(refs)
        if sample_weight is not None:
            import ray

            from logosp.grouping.block_gft import check_shard_weight

            weights = [ray.put(check_shard_weight(w, sizes[i], f"sample_weight[{i}]"))
                       for i, w in enumerate(sample_weight)]
        assignment = _assign(sizes, W)
        sources = [[(i, int(offsets[i]), refs[i], weights[i]) for i in part]
                   for part in assignment]
        ck.reread = True  # the blocks can read their shards again: no checkpoint holds them
        warm = (None if init_eigenvectors is None else
                _warm_parts(init_eigenvectors, offsets, assignment))
        gamma = 1.0 / d if self.gamma == "auto" else float(self.gamma)

        def cb(stage, info):
            self.callback(stage, {**info, "worker_pids": list(ex.pids),
                                  "driver_objects": dict(ex.driver_objects)})
        validate_s = time.perf_counter() - t
        res = fit_blocks(
            ex, sources, n_features=d, n_classes=self.n_classes, n_groups=self.n_groups,
            n_neighbors=self.n_neighbors, gamma=gamma, n_patterns=n_patterns,
            pattern_weighting=weighting, index=self.index, reduce_dim=self.reduce_dim,
            n_candidates=self.n_candidates, nprobe=self.nprobe, exact_max=self.exact_max,
            n_init=self.n_init, tol=self.tol, solver=self.solver, max_iter=self.max_iter,
            random_state=seed,
            kmeans_sample=self.kmeans_sample, recall_sample=self.recall_sample,
            callback=cb if self.callback is not None else None,
            checkpoint=ck, warm_start=warm, keep_eigenvectors=bool(self.keep_eigenvectors),
            verbose=bool(self.verbose))
        res["validate_s"] = validate_s
        res["n_features"] = d
        return res

    def fit_predict(self, shards, y=None, sample_weight=None, init_eigenvectors=None):
        """Fit and return ``labels_``."""
        return self.fit(shards, sample_weight=sample_weight,
                        init_eigenvectors=init_eigenvectors).labels_

    # ---------------------------------------------------------------------------- inference
    def predict(self, X):
        """Class of each row of an in-memory ``X``: cosine argmax to ``cluster_centers_``.

        Returns
        -------
        labels : ndarray of shape (n_samples,), int64
        """
        from logosp.grouping.block_gft import cosine_predict

        check_is_fitted(self)
        return cosine_predict(X, self.cluster_centers_, self.n_features_in_, type(self).__name__)

    def transform(self, X):
        """Cosine similarity of each row to each class centroid, float32 (n_samples, n_classes)."""
        from logosp.grouping.block_gft import cosine_predict

        check_is_fitted(self)
        return cosine_predict(X, self.cluster_centers_, self.n_features_in_, type(self).__name__,
                              similarities=True)

    def __sklearn_tags__(self):
        tags = super().__sklearn_tags__()
        tags.input_tags.allow_nan = False
        return tags
