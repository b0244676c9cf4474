"""The command lanes' worker: runs one command at a time through a `CommandHandler`.

Every command it takes gets exactly one result: the handler's, or a refusal (`timeout`,
the handler's `CommandError`, `preempted` when a safety command cancelled it under the
worker, `internal_error` for a bug). It never touches the vehicle itself.
"""

from __future__ import annotations

import asyncio
import logging
from collections.abc import Callable
from typing import Protocol

from companiond.messages import Command, CommandError, ErrorCode, Result
from companiond.mqtt.lanes import Work

log = logging.getLogger(__name__)

# A command that takes longer is abandoned (Flight aborts and holds on cancellation).
COMMAND_TIMEOUT_S = 60.0


class CommandHandler(Protocol):
    """Carries out one validated command; raise CommandError for a refusal."""

    async def handle(self, command: Command) -> Result:
        """Run the command and return its result."""
        ...


async def run_commands(
    queue: asyncio.Queue[Work],
    handler: CommandHandler,
    timeout_s: float,
    on_done: Callable[[], None],
) -> None:
    """Take commands from `queue` one at a time, forever; `on_done` after each."""
    while True:
        command, future, _ = await queue.get()
        # Its own task, so that a safety command can pre-empt it (cancel it) without
        # touching this worker.
        work = asyncio.create_task(
            handler.handle(command), name=f"mqtt {command.command} {command.id}"
        )
        try:
            async with asyncio.timeout(timeout_s):
                result = await work
        except TimeoutError:
            log.error("command %s %r timed out", command.command, command.id)  # noqa: TRY400
            result = Result.failure(
                command.id,
                ErrorCode.TIMEOUT,
                f"the command did not finish within {timeout_s:g} s; "
                "check the vehicle and the state topic before retrying",
                command.command,
            )
        except CommandError as exc:
            result = Result.failure(command.id, exc.code, exc.message, command.command)
        except asyncio.CancelledError:
            me = asyncio.current_task()
            if me is not None and me.cancelling():
                work.cancel()
                raise
            # The command was cancelled under it, not this worker: pre-empted by a safety
            # command, or the flight torn down. Answer it and go on serving.
            log.error("command %s %r was cancelled", command.command, command.id)  # noqa: TRY400
            result = Result.failure(
                command.id,
                ErrorCode.PREEMPTED,
                "the command was interrupted (pre-empted by mission.abort, mission.pause "
                "or hold, or the flight stopped); check the state topic",
                command.command,
            )
        except Exception:
            log.exception("command %s %r failed", command.command, command.id)
            result = Result.failure(
                command.id,
                ErrorCode.INTERNAL_ERROR,
                "the daemon failed to carry out the command; see its log",
                command.command,
            )
        _log_result(command, result)
        if not future.done():
            future.set_result(result)
        on_done()


def _log_result(command: Command, result: Result) -> None:
    if result.ok:
        log.info("command %s %r done", command.command, command.id)
    else:
        err = result.error
        log.warning(
            "command %s %r refused: %s",
            command.command,
            command.id,
            f"{err.code}: {err.message}" if err else "?",
        )
