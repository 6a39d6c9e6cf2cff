"""python -m chief: the chief of a run."""

from __future__ import annotations

from proto import Keys, RunConfig
from proto.runtime import (
    EXIT_FAILED,
    EXIT_INTERRUPTED,
    EXIT_LOST,
    EXIT_PEER_MISSING,
    ExitWatchdog,
    exit_now,
    join_run,
    parse,
    refuse_if_alive,
    setup_logging,
    stop_event,
)
from proto.transport import close_session


def main(args: list[str] | None = None) -> int:
    cfg = parse(RunConfig, "IPE chief: picks the best learner and beta (eq. 2) every M time steps.", args)
    log = setup_logging("chief")
    stop = stop_event()
    keys = Keys(cfg.run)
    session = join_run(cfg, "chief")
    watchdog = ExitWatchdog(stop, log)
    chief = None
    token = None
    try:
        refuse_if_alive(session, keys.alive("chief", 0), f"a chief of run {cfg.run}")
        from chief.server import Chief, ChiefError

        cfg.write(cfg.run_path() / "config.json")
        chief = Chief(cfg, session, out=lambda line: print(line, flush=True))
        token = session.liveliness().declare_token(keys.alive("chief", 0))
        log.info("chief of run %s: waiting for %d learners (up to %.0f s)", cfg.run, cfg.learners,
                 cfg.start_timeout)
        try:
            code = chief.serve(stop)
        except ChiefError as exc:
            log.error("%s", exc)
            return EXIT_PEER_MISSING
        if stop.is_set():
            # Complete rows only: the learners' checkpoints carry the rest, which a resumed run's
            # learners publish again (a row written now with some learners' results would stay so).
            with watchdog.paused():
                chief.core.curve.write()
                if chief.core.phase == "run":
                    chief.save(stopping=True)  # a run stopped by a signal resumes from here (--resume)
            return EXIT_INTERRUPTED
        return code if code in (0, 1, EXIT_LOST) else EXIT_FAILED
    finally:
        if token is not None:
            token.undeclare()
        if chief is not None:
            chief.close(watchdog.paused)
        close_session(session)


if __name__ == "__main__":
    try:
        code = main()
    except SystemExit as exc:  # fail(): its message is out, its code stands
        code = exc.code if isinstance(exc.code, int) else 1
    exit_now(code)
