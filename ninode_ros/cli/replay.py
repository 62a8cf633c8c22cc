"""`ninode replay SESSION.mcap`: republish a recorded session on ROS 2 (ros.playback), or with `--verify` check
its commands offline (sessions.verify). Every option is checked before ROS starts; every problem is one line and
exit status 2. Exit status of --verify: 0 verified, 1 not verified, 2 verification impossible."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ninode_ros.model.jax_config import configure_jax
from ninode_ros.ros.playback import (
    DEFAULT_MAX_GAP,
    MAX_MAX_GAP,
    MAX_RATE,
    MAX_WAIT,
    MIN_RATE,
    load_recording,
    play_interruptible,
    playback_publishers,
)
from ninode_ros.sessions.reader import SessionFileError, describe_rejected, one_line_warnings, read_session
from ninode_ros.sessions.record import (
    AnalysisError,
    check_plant,
    describe_plant,
    load_session_controller,
    session_record,
)
from ninode_ros.sessions.schema import package_version
from ninode_ros.sessions.verify import (
    MAX_TOLERANCE,
    VERIFY_TOLERANCE,
    ReplayError,
    checked_number,
    verdict,
    verify_commands,
)
from ninode_ros.text import clip


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument('session', type=Path, help='the recorded session (.mcap)')
    parser.add_argument('--rate', type=float, default=1.0,
                        help=f'playback speed factor in [{MIN_RATE:g}, {MAX_RATE:g}] (default 1: recorded timing)')
    parser.add_argument('--max-gap', type=float, default=DEFAULT_MAX_GAP, metavar='SECONDS',
                        help='longest wall-clock pause between two messages; longer recorded gaps are cut to it and '
                             f'counted (default {DEFAULT_MAX_GAP:g})')
    parser.add_argument('--loop', action='store_true', help='repeat until interrupted')
    parser.add_argument('--topics', nargs='+', metavar='TOPIC', help='replay only these topics (default: all)')
    parser.add_argument('--wait-for-subscribers', type=float, default=0.0, metavar='SECONDS',
                        help='wait up to this long for every replayed topic to have a subscriber before playing')
    parser.add_argument('--verify', action='store_true',
                        help='no ROS: recompute the commands with the controller and compare with the recorded ones')
    parser.add_argument('--controller', type=Path,
                        help='with --verify: this controller parameter file instead of the one the session names')
    parser.add_argument('--tolerance', type=float, default=VERIFY_TOLERANCE,
                        help=f'with --verify: largest accepted force deviation (default {VERIFY_TOLERANCE:g}, at most '
                             f'{MAX_TOLERANCE:g})')
    parser.add_argument('--allow-incomplete', action='store_true',
                        help='with --verify: a recording cut short (killed recorder) verifies on what was read')


def run(args) -> int:
    if args.verify:
        return run_verify(args)
    with one_line_warnings('replay'):
        return _run_playback(args)


def _run_playback(args) -> int:
    try:
        checked_number('--rate', args.rate, MIN_RATE, MAX_RATE)
        checked_number('--max-gap', args.max_gap, 0.0, MAX_MAX_GAP, low_open=True)
        checked_number('--wait-for-subscribers', args.wait_for_subscribers, 0.0, MAX_WAIT)
        recording = load_recording(args.session, args.topics)
        playback_publishers(recording)          # every type installed, every QoS usable, before ROS starts
    except ReplayError as e:
        print(f'replay: {e}', file=sys.stderr)
        return 2
    except MemoryError:
        print(f'replay: {args.session}: not enough memory to load the session', file=sys.stderr)
        return 2
    if recording.skipped:
        print(f'replay: {recording.skipped} messages on undefined or duplicate channels are not replayed')


    try:
        counts = play_interruptible(recording, rate=args.rate, loop=args.loop,
                                    wait_for_subscribers=args.wait_for_subscribers, max_gap=args.max_gap)
    except KeyboardInterrupt:
        print('replay: interrupted')
        return 0
    print('replay: published ' + ', '.join(f'{t} {n}' for t, n in sorted(counts.items())))
    return 0


def run_verify(args) -> int:
    with one_line_warnings('replay --verify'):
        return _run_verify(args)


def _run_verify(args) -> int:

    configure_jax()

    try:
        tolerance = checked_number('--tolerance', args.tolerance, 0.0, MAX_TOLERANCE)
        session = read_session(args.session)
        record = session_record(session)
        controller = load_session_controller(session, args.controller)
        result = verify_commands(record, controller.params, tolerance,
                                 cut=args.allow_incomplete and not session.recovery.complete)
        plant = check_plant(session, controller)
    except (SessionFileError, AnalysisError, ReplayError) as e:
        print(f'replay --verify: {e}', file=sys.stderr)
        return 2
    except MemoryError:
        print(f'replay --verify: {args.session}: not enough memory to verify the session', file=sys.stderr)
        return 2
    recorded_version, running_version = session.metadata.package_version, package_version()
    recorded_text = clip(recorded_version, 60) if recorded_version else '(version not recorded)'
    print(f'controller: {controller.describe()}')
    print(f'recorded with ninode_ros {recorded_text}; verifying with {running_version}')
    for line in describe_plant(plant):
        print(line)
    skipped = describe_rejected(session.rejected)
    if skipped:
        print(skipped)
    print(f'{record.mode} session, {result.note}')
    print(f'max force deviation: {result.force_deviation:.3e} over {result.ticks} ticks (tolerance {tolerance:g})')
    if result.state_deviation is not None:
        print(f'max controller-state deviation: {result.state_deviation:.3e}')
    reasons = verdict(session, record, controller, result, tolerance, args.allow_incomplete, plant)
    for reason in reasons:
        print(f'FAIL: {clip(reason, 600)}')
    if reasons and result.first_bad_tick is not None and controller.hash_matches \
            and recorded_version != running_version:
        print(f'  (the weights match, but the session was recorded with ninode_ros {recorded_text}: the model '
              f'code may differ; verify with that version)')
    if not reasons:
        print('OK: the recorded commands are reproduced'
              + ('' if session.recovery.complete else f' (incomplete recording: the {session.recovery.messages} '
                 'messages before the cut)'))
    return 1 if reasons else 0
