"""python -m learner --id I: one learner of a run."""

from __future__ import annotations

from proto import Keys, LearnerConfig
from proto.events import configure, said
from proto.runtime import (
    EXIT_BAD_INPUT,
    EXIT_INTERRUPTED,
    EXIT_OK,
    EXIT_PEER_MISSING,
    ExitWatchdog,
    exit_now,
    fail,
    join_run,
    parse,
    placement,
    refuse_if_alive,
    refuse_if_foreign,
    setup_logging,
    stop_event,
)
from proto.transport import close_session, wait_alive


def main(args: list[str] | None = None) -> int:
    cfg = parse(LearnerConfig, "IPE learner i: its env copy and its base algorithm with the IPE term of its method "
                "(eq. 6, 18, 19).", args)
    log = setup_logging(f"learner{cfg.id}")
    from learner.checks import bad_input

    events = configure(cfg.run_path(), f"learner{cfg.id}")
    events.emit("started", **placement())
    why = bad_input(cfg)  # before anything is started; on a Slurm node, the node's own device
    if why is not None:
        events.emit("refused", reason=why)
        fail(why, EXIT_BAD_INPUT)
    stop = stop_event()
    # torch, gymnasium and MuJoCo (seconds), then the child processes, forked while this process has no
    # other thread and no Zenoh session, so that they share these modules instead of loading them again
    # (learner/child.py).
    from learner.agent import Learner, fork_children
    from learner.envproc import EnvProcessError
    from learner.stops import PeerLost

    children = fork_children(cfg)
    if stop.is_set():
        children.close()
        return EXIT_INTERRUPTED
    watchdog = ExitWatchdog(stop, log)  # its thread only now: the children are forked
    keys = Keys(cfg.run)
    try:
        session = join_run(cfg, f"learner{cfg.id}")
    except BaseException:
        children.close()
        raise
    learner = None
    token = None
    try:
        refuse_if_alive(session, keys.alive("learner", cfg.id), f"learner {cfg.id} of run {cfg.run}")
        said(log, "waiting_for_chief", "waiting up to {timeout:.0f} s for the chief of run {run}",
             timeout=cfg.peer_timeout, run=cfg.run)
        if not wait_alive(session, keys.alive("chief", 0), cfg.peer_timeout, stop):
            if stop.is_set():
                return EXIT_INTERRUPTED
            fail(f"the chief of run {cfg.run} did not appear within {cfg.peer_timeout:.0f} s "
                 f"(--peer-timeout); is it running and connected to {cfg.connect or cfg.endpoint}?",
                 EXIT_PEER_MISSING)
        refuse_if_foreign(session, cfg, cfg.peer_timeout, stop)
        learner = Learner(cfg, session, children, stop)
        token = session.liveliness().declare_token(keys.alive("learner", cfg.id))
        try:
            learner.fetch_initial_guide(cfg.start_timeout + cfg.peer_timeout)
            events.emit("running", t=learner.t)
            learner.run(stop)
        except (PeerLost, EnvProcessError) as exc:
            # After a signal these follow from it (its peers, or a child caught starting up, got it too):
            # the learner still keeps the checkpoint the signal promises.
            if not stop.is_set():
                fail(str(exc), EXIT_PEER_MISSING if isinstance(exc, PeerLost) else 1)
            log.info("after the signal: %s", exc)
        if stop.is_set():
            log.info("stopped by signal at t = %d", learner.t)
            with watchdog.paused():
                learner.save()  # a run stopped by a signal resumes from here (--resume)
            events.emit("stopped", t=learner.t, by="signal")
            return EXIT_INTERRUPTED
        log.info("done at t = %d (%d env steps, %d updates, %.1f updates/s since the first update, %.1f s waiting "
                 "at period barriers)", learner.t, learner.experience.env_steps, learner.algo.updates,
                 learner.mean_update_rate(), learner.barrier_s)
        events.emit("done", t=learner.t, env_steps=learner.experience.env_steps, updates=learner.algo.updates)
        return EXIT_OK
    finally:
        if token is not None:
            token.undeclare()
        if learner is not None:
            learner.close()
        else:
            children.close()
        close_session(session)


if __name__ == "__main__":
    try:
        code = main()
    except SystemExit as exc:  # fail(): its message is out, its code stands
        code = exc.code if isinstance(exc.code, int) else 1
    exit_now(code)
