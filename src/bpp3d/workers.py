"""Spawned worker processes that serve requests over a pipe (rollout shards, search trees)."""

from __future__ import annotations

import multiprocessing as mp


def spawn(target, arg_tuples) -> tuple[list, list]:
    """One spawned daemon process per args tuple, running ``target(conn, *args)``; returns the
    parent ends of the pipes and the processes. Spawned, not forked: a torch parent is safe."""
    ctx = mp.get_context("spawn")
    conns, procs = [], []
    for args in arg_tuples:
        a, b = ctx.Pipe()
        p = ctx.Process(target=target, args=(b, *args), daemon=True)
        p.start()
        b.close()
        conns.append(a)
        procs.append(p)
    return conns, procs


def stop(conns, procs, close_msg) -> None:
    """Ask each worker to exit with ``close_msg``; terminate any still alive after 5 s."""
    for c, p in zip(conns, procs):
        try:
            c.send(close_msg)
        except (BrokenPipeError, OSError):
            pass
        p.join(timeout=5)
        if p.is_alive():
            p.terminate()
