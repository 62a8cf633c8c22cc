"""The plant's own report of what it simulates: the chain, its content hash and certificate constants (eta, K).

The plant node publishes it (JSON in a std_msgs/String on PLANT_REPORT_TOPIC, reliable + transient local, so a late
subscriber still gets it); the controller compares it with the plant it certified against before it applies any
force, the recorder records it, and replay --verify / analyze compare the recorded report with the plant the
controller file was certified for. A parameter file can be read two ways, a command line can override it; the
report is what actually runs.

`PlantReport.from_json` never trusts the numbers it is given: it rebuilds the chain from the reported description
(validated like any plant file) and recomputes the hash, eta and K, refusing a report whose numbers disagree.
No ROS here: the nodes, the reader and the tests share this module.
"""
from __future__ import annotations

import dataclasses
import json
import math

import numpy as np

from ninode_ros.text import clip, refuse_constant
from plant_sim.chain import PlantDescriptionError
from plant_sim.dynamics import plant_eta, plant_stiffness
from plant_sim.imperfections import NONE, ImperfectionError, Imperfections, imperfections_from_dict
from plant_sim.plant_file import PlantDescription, plant_from_dict

PLANT_REPORT_TYPE = 'std_msgs/msg/String'
REPORT_FORMAT = 1
MAX_REPORT_BYTES = 1 << 20          # a report longer than this is refused unread
RELATIVE_TOLERANCE = 1e-12          # reported eta / K vs recomputed


class PlantReportError(ValueError):
    """A plant report that is malformed or whose numbers do not follow from its description."""


@dataclasses.dataclass(frozen=True)
class PlantReport:
    """What a plant node simulates. Every instance is consistent: content_hash, eta and stiffness follow from chain."""

    chain: PlantDescription        # a ChainDescription or an MjcfDescription
    session_id: str = ''
    force_limit: float = math.inf
    imperfections: Imperfections = NONE   # what the node adds to the model (sensor, actuator, hidden mode)

    @property
    def content_hash(self) -> str:
        return self.chain.content_hash()

    @property
    def eta(self) -> float:
        return plant_eta(self.chain)

    @property
    def stiffness(self) -> np.ndarray:
        return plant_stiffness(self.chain)

    def to_dict(self) -> dict:
        return {'format': REPORT_FORMAT, 'session_id': self.session_id, 'content_hash': self.content_hash,
                'n': self.chain.n, 'eta': self.eta, 'stiffness': [float(v) for v in self.stiffness.ravel()],
                'force_limit': self.force_limit if math.isfinite(self.force_limit) else None,
                'description': self.chain.to_dict(),
                'imperfections': self.imperfections.to_dict() if self.imperfections.active else None}

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True, allow_nan=False)

    @classmethod
    def from_json(cls, text) -> PlantReport:
        """Parse and check a report (PlantReportError with a one-line reason)."""
        if isinstance(text, bytes):
            if len(text) > MAX_REPORT_BYTES:
                raise PlantReportError(f'plant report: {len(text)} bytes, more than {MAX_REPORT_BYTES}')
            try:
                text = text.decode('utf-8')
            except UnicodeDecodeError:
                raise PlantReportError('plant report: not UTF-8') from None
        if not isinstance(text, str):
            raise PlantReportError(f'plant report: expected text, got {type(text).__name__}')
        if len(text) > MAX_REPORT_BYTES:
            raise PlantReportError(f'plant report: {len(text)} characters, more than {MAX_REPORT_BYTES}')
        try:
            doc = json.loads(text, parse_constant=refuse_constant)
        except (ValueError, RecursionError) as e:
            raise PlantReportError(f'plant report: not valid JSON ({clip(str(e), 120)})') from None
        return cls.from_dict(doc)

    @classmethod
    def from_dict(cls, doc) -> PlantReport:
        if not isinstance(doc, dict):
            raise PlantReportError('plant report: expected a JSON object')
        if doc.get('format') != REPORT_FORMAT:
            raise PlantReportError(f'plant report: format {clip(repr(doc.get("format")), 60)}, this reader knows '
                                   f'{REPORT_FORMAT}')
        session_id = doc.get('session_id', '')
        if not isinstance(session_id, str) or len(session_id) > 256:
            raise PlantReportError(f'plant report: session_id {clip(repr(session_id), 60)} must be a short string')
        limit = doc.get('force_limit')
        if limit is None:
            limit = math.inf
        elif isinstance(limit, bool) or not isinstance(limit, (int, float)) or not limit > 0:
            raise PlantReportError(f'plant report: force_limit {clip(repr(limit), 60)} must be a positive number or '
                                   'null')
        try:
            chain = plant_from_dict(doc.get('description'))
        except PlantDescriptionError as e:
            raise PlantReportError(f'plant report: description: {e}') from None
        try:
            imperfections = imperfections_from_dict(doc.get('imperfections'), chain.joint_names, chain.timestep)
        except ImperfectionError as e:
            raise PlantReportError(f'plant report: {e}') from None
        report = cls(chain=chain, session_id=session_id, force_limit=float(limit), imperfections=imperfections)
        if doc.get('content_hash') != report.content_hash:
            raise PlantReportError(f'plant report: content_hash {clip(repr(doc.get("content_hash")), 60)} does not '
                                   f'match its description ({report.content_hash[:12]})')
        if doc.get('n') != chain.n:
            raise PlantReportError(f'plant report: n = {clip(repr(doc.get("n")), 60)} but the description has '
                                   f'{chain.n} masses')
        if not _close(doc.get('eta'), report.eta):
            raise PlantReportError(f'plant report: eta = {clip(repr(doc.get("eta")), 60)} but its description gives '
                                   f'{report.eta!r}')
        stiffness = doc.get('stiffness')
        expected = report.stiffness.ravel()
        if not (isinstance(stiffness, list) and len(stiffness) == expected.size
                and all(_close(a, float(b)) for a, b in zip(stiffness, expected))):
            raise PlantReportError('plant report: stiffness does not match its description')
        return report


def mismatch(report: PlantReport, expected: PlantDescription) -> str | None:
    """Why the reported plant is not `expected` (None when it is): content hash and size compared."""
    if report.chain.n != expected.n:
        return f'the plant simulates {report.chain.n} masses, expected {expected.n}'
    if report.content_hash != expected.content_hash():
        return (f'the plant simulates the chain {report.content_hash[:12]} (eta = {report.eta:.6g}), not '
                f'{expected.content_hash()[:12]} (eta = {plant_eta(expected):.6g})')
    return None


def _close(value, expected: float) -> bool:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        return False
    return abs(value - expected) <= RELATIVE_TOLERANCE * max(1.0, abs(expected))
