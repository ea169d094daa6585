"""A batch of environments stepped in-process with auto-reset (the rollout side of training).

Our environment step costs tens of microseconds, so for a handful of envs an in-process loop
beats worker processes on two cores.
"""

from __future__ import annotations

import numpy as np

from bpp3d.env.env import OnlineBPPEnv


class BatchEnv:
    """``n`` environments with shared options; ``step`` auto-resets finished ones."""

    def __init__(self, n: int, seed: int = 0, **env_kwargs):
        self.envs = [OnlineBPPEnv(**env_kwargs) for _ in range(n)]
        self.n = n
        self._obs = [e.reset(seed=seed + i)[0] for i, e in enumerate(self.envs)]
        self.episode_util: list[float] = []
        self.episode_items: list[int] = []

    def observations(self):
        o = self._obs
        return (np.stack([x["heightmap"] for x in o]), np.stack([x["boxes"] for x in o]),
                np.stack([x["mask"] for x in o]))

    def step(self, actions: np.ndarray):
        rewards = np.zeros(self.n, dtype=np.float32)
        dones = np.zeros(self.n, dtype=np.float32)
        for i, (env, a) in enumerate(zip(self.envs, actions)):
            obs, r, term, trunc, info = env.step(tuple(int(v) for v in a))
            rewards[i] = r
            if term or trunc:
                dones[i] = 1.0
                self.episode_util.append(info["utilization"])
                self.episode_items.append(info["items"])
                obs, _ = env.reset()
            self._obs[i] = obs
        return rewards, dones

    def pop_episodes(self) -> tuple[list[float], list[int]]:
        u, k = self.episode_util, self.episode_items
        self.episode_util, self.episode_items = [], []
        return u, k

    # -- sharding (worker processes, Ray actors) ---------------------------------------------
    @classmethod
    def from_envs(cls, envs: list[OnlineBPPEnv], obs: list) -> "BatchEnv":
        b = cls.__new__(cls)
        b.envs, b._obs, b.n = list(envs), list(obs), len(envs)
        b.episode_util, b.episode_items = [], []
        return b

    def split(self, k: int) -> list["BatchEnv"]:
        """``k`` contiguous shards (env order kept), for workers."""
        cuts = np.linspace(0, self.n, k + 1).round().astype(int)
        return [BatchEnv.from_envs(self.envs[a:b], self._obs[a:b])
                for a, b in zip(cuts[:-1], cuts[1:]) if b > a]

    @classmethod
    def merge(cls, shards: list["BatchEnv"]) -> "BatchEnv":
        out = cls.from_envs([e for s in shards for e in s.envs], [o for s in shards for o in s._obs])
        for s in shards:
            out.episode_util += s.episode_util
            out.episode_items += s.episode_items
        return out


def _worker(conn, shard: BatchEnv) -> None:
    """A rollout worker process: serves its shard over a pipe until told to close."""
    try:
        while True:
            cmd, arg = conn.recv()
            if cmd == "step":
                r, d = shard.step(arg)
                conn.send((r, d, shard.observations()))
            elif cmd == "obs":
                conn.send(shard.observations())
            elif cmd == "pop":
                conn.send(shard.pop_episodes())
            elif cmd == "get":
                conn.send(shard)
            elif cmd == "close":
                break
    except (EOFError, KeyboardInterrupt):
        pass
    finally:
        conn.close()


class _Remote:
    """Shared logic of sharded batches: actions split by shard, results concatenated."""

    n: int
    sizes: list[int]

    def _cat_obs(self, parts) -> tuple:
        return tuple(np.concatenate([p[i] for p in parts]) for i in range(3))

    def _split_actions(self, actions: np.ndarray) -> list[np.ndarray]:
        return np.split(np.asarray(actions), np.cumsum(self.sizes)[:-1])

    def observations(self):
        return self._obs

    def step(self, actions: np.ndarray):
        parts = self._call_step(self._split_actions(actions))
        self._obs = self._cat_obs([p[2] for p in parts])
        return (np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts]))

    def pop_episodes(self) -> tuple[list[float], list[int]]:
        u, k = [], []
        for uu, kk in self._call("pop"):
            u += uu
            k += kk
        return u, k

    def to_local(self) -> BatchEnv:
        """The envs as one in-process batch (for checkpoints; episodes not yet popped kept)."""
        return BatchEnv.merge(self._call("get"))

    def __getstate__(self):  # pickling a sharded batch stores its envs, not its workers
        raise TypeError("pickle .to_local() instead")

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class ProcessBatchEnv(_Remote):
    """A :class:`BatchEnv` sharded over ``workers`` local processes (spawned, so a torch parent
    is safe). Same interface; the same envs give the same trajectories as in-process."""

    def __init__(self, batch: BatchEnv, workers: int):
        from bpp3d import workers as W

        shards = batch.split(max(1, min(workers, batch.n)))
        self.n, self.sizes = batch.n, [s.n for s in shards]
        self._conns, self._procs = W.spawn(_worker, [(s,) for s in shards])
        self._obs = self._cat_obs(self._call("obs"))

    def _call(self, cmd, args=None):
        for i, c in enumerate(self._conns):
            c.send((cmd, None if args is None else args[i]))
        return [c.recv() for c in self._conns]

    def _call_step(self, actions):
        return self._call("step", actions)

    def close(self) -> None:
        from bpp3d import workers as W

        W.stop(self._conns, self._procs, ("close", None))
        self._conns, self._procs = [], []


class RayBatchEnv(_Remote):
    """A :class:`BatchEnv` sharded over ``workers`` Ray actors of the cluster at ``address``
    (``ray.init(address=...)``; ``"local"`` starts a private one)."""

    def __init__(self, batch: BatchEnv, workers: int, address: str):
        ray = ray_init(address)

        @ray.remote(num_cpus=0)  # no CPU reserved: evaluation tasks must still get scheduled
        class Shard:
            def __init__(self, shard):
                import copy

                self.shard = copy.deepcopy(shard)  # Ray hands numpy arguments over read-only

            def step(self, a):
                r, d = self.shard.step(a)
                return r, d, self.shard.observations()

            def call(self, cmd):
                s = self.shard
                return {"obs": s.observations, "pop": s.pop_episodes, "get": lambda: s}[cmd]()

        shards = batch.split(max(1, min(workers, batch.n)))
        self.n, self.sizes = batch.n, [s.n for s in shards]
        self._ray = ray
        self._actors = [Shard.remote(s) for s in shards]
        self._obs = self._cat_obs(self._call("obs"))

    def _call(self, cmd):
        return self._ray.get([a.call.remote(cmd) for a in self._actors])

    def _call_step(self, actions):
        return self._ray.get([a.step.remote(x) for a, x in zip(self._actors, actions)])

    def close(self) -> None:
        for a in self._actors:
            self._ray.kill(a)
        self._actors = []


class RayUnavailable(OSError):
    """Ray is not installed, or the cluster cannot be reached (a one-line CLI error)."""


def _host_port(address: str) -> tuple[str, str]:
    host, _, port = address.removeprefix("ray://").rpartition(":")
    return host, port


def _reachable(address: str, timeout: float = 5.0) -> None:
    """Fail fast when nothing listens at ``host:port`` (ray.init would retry for minutes)."""
    import socket

    host, port = _host_port(address)
    if not host or not port.isdigit():
        raise RayUnavailable(f"bad Ray address {address!r}; use HOST:PORT or 'local'")
    try:
        socket.create_connection((host, int(port)), timeout=timeout).close()
    except OSError as e:
        raise RayUnavailable(f"cannot connect to Ray at {address!r}: "
                             f"{e.strerror or type(e).__name__}") from None


def ray_init(address: str):
    """Connect to the Ray cluster at ``address`` once per process (``"local"``: start a private
    one bound to 127.0.0.1 with its files in a temp folder); a clear error without Ray."""
    import os

    loopback = address == "local" or _host_port(address)[0] in ("127.0.0.1", "localhost")
    if loopback:  # Ray otherwise swaps the loopback address for the machine's network address
        os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")
    try:
        import ray
    except ImportError:
        raise RayUnavailable("--ray needs Ray: pip install 'bpp3d[ray]'") from None
    if not ray.is_initialized():
        import tempfile

        kw = dict(include_dashboard=False, log_to_driver=False, logging_level="ERROR")
        if address == "local":
            ray.init(_node_ip_address="127.0.0.1", _temp_dir=tempfile.mkdtemp(prefix="bpp3d-ray-"),
                     **kw)
        else:
            if loopback:
                kw["_node_ip_address"] = "127.0.0.1"
            _reachable(address)
            try:
                ray.init(address=address, **kw)
            except Exception as e:  # unreachable cluster, bad address
                raise RayUnavailable(f"cannot connect to Ray at {address!r}: "
                                   f"{str(e).splitlines()[0] if str(e) else type(e).__name__}") from None
    return ray
