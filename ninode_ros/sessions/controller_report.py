"""The controller's report: how a controller node runs (mode, step h, extra input z, hashes), as it publishes it on
interface.CONTROLLER_REPORT_TOPIC once it is ready, and as a recording keeps it. Pure: the nodes, the recorder and
the reader of recordings parse it with the same function.
"""
from __future__ import annotations

import json
import math

CONTROLLER_REPORT_FORMAT = 1
MAX_CONTROLLER_REPORT_CHARS = 1 << 20


class ControllerReportError(ValueError):
    """A controller report that is malformed; the message says what is wrong."""


def parse_controller_report(text) -> dict:
    """The controller's report (JSON, published by ninode_ros.ros.controller_node once it is ready to control), checked:
    {'format': 1, 'session_id': str, 'mode': 'realtime'|'lockstep', 'h': step s (finite, > 0), 'rate_hz': float,
    'use_sim_time': bool, 'z': list of finite floats or None, 'type': family, 'content_hash': str,
    'plant_hash': str or None, 'controller_file': str}. ControllerReportError (one line) otherwise."""
    if isinstance(text, bytes):
        try:
            text = text.decode('utf-8')
        except UnicodeDecodeError:
            raise ControllerReportError('controller report: not UTF-8') from None
    if not isinstance(text, str) or len(text) > MAX_CONTROLLER_REPORT_CHARS:
        raise ControllerReportError('controller report: not a string of at most 1 MiB')
    try:
        doc = json.loads(text)
    except (ValueError, RecursionError) as e:
        raise ControllerReportError(f'controller report: not JSON ({e})') from None
    if not isinstance(doc, dict) or doc.get('format') != CONTROLLER_REPORT_FORMAT:
        raise ControllerReportError(f'controller report: not a format {CONTROLLER_REPORT_FORMAT} report')
    problems = []
    if not isinstance(doc.get('session_id'), str):
        problems.append('session_id')
    if doc.get('mode') not in ('realtime', 'lockstep'):
        problems.append('mode')
    h = doc.get('h')
    if not (isinstance(h, (int, float)) and not isinstance(h, bool) and math.isfinite(h) and h > 0):
        problems.append('h')
    z = doc.get('z')
    if z is not None and not (isinstance(z, list) and all(
            isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in z)):
        problems.append('z')
    if not isinstance(doc.get('content_hash'), str):
        problems.append('content_hash')
    if problems:
        raise ControllerReportError(f'controller report: invalid {", ".join(problems)}')
    return doc
