"""The variants request handler: method variants added or removed while the service runs.

A request is validated as ``serve --param`` would validate it (and against the limits),
then applied to every rig from its next batch and to the recording; the answer lists the
methods running. The last answers are kept by request ``id``: a request asked again
(its answer was lost) gets the same answer, applied once.
"""

from __future__ import annotations

import dataclasses
import json
from collections import OrderedDict
from collections.abc import Callable, Mapping

import zenoh

import estimators
from estimators.params import shortened

from ..core import messages
from ..core.budget import variant_refusal
from ..core.config import MethodConfig, ServiceConfig
from ..core.kinds import StreamWarning
from ..core.recording.interface import Recording
from .intake import Item
from .rig import Rig

MAX_VARIANTS = 16  # methods added while running, at most (beyond the configured ones)
VARIANT_ANSWERS_KEPT = 64  # answers of the last requests, by id (a request asked again)


class VariantsController:
    """Validates, applies and answers variants requests (worker thread); answers a
    request refused before the worker saw it (callback thread)."""

    def __init__(
        self,
        config: ServiceConfig,
        rigs: Mapping[str, Rig],
        recording: Recording,
        log: Callable[[str], None],
    ) -> None:
        self.member, self.group = config.name, config.group
        self.configured = frozenset(m.name for m in config.methods)  # not variants
        self.rigs = rigs
        self.recording = recording
        self.log = log
        self._answers: OrderedDict[str, tuple[bool, str | None]] = OrderedDict()
        self.refused = 0  # requests refused (a bad or over-budget method, the cap, ...)

    def handle(self, item: Item, config: ServiceConfig) -> ServiceConfig:
        """``{"op": "add", "name", "method", "params"}``, ``{"op": "remove", "name"}`` or
        ``{"op": "list"}`` against the running ``config``: refused with the messages of
        ``serve --param`` (and of the limits), else applied to every rig from its next
        batch. Answers it; returns the configuration in force after it."""
        req_id = None
        try:
            req = json.loads(item.payload or b"{}")
            if not isinstance(req, dict):
                raise ValueError("a request is a JSON object with an op")
            op = req.get("op", "list")
            if op == "list":
                self.answer(item.request, config, True)
                return config
            req_id = req.get("id")
            if not isinstance(req_id, str) or len(req_id) > 64:
                req_id = None
            if req_id in self._answers:  # applied already: answered the same
                self.answer(item.request, config, *self._answers[req_id])
                return config
            new = dataclasses.replace(config, methods=self._methods(op, req, config))  # validates
        except ValueError as exc:
            self.refused += 1
            if self.refused <= 20:  # (then only counted: a peer may keep asking)
                self.log(f"[service] variant refused: {exc}")
            self.answer(item.request, config, False, str(exc), req_id)
            return config
        warnings = self._apply(new)
        what = f"{op} {req.get('name')}" + (
            f" ({req.get('method')} {shortened(req.get('params') or {})})" if op == "add" else ""
        )
        self.log(f"[service] variant {what}: on {len(self.rigs)} rig(s) from their next batch")
        for kind, text in warnings:
            self.log(f"[service] {kind}: {text}")
        self.answer(item.request, new, True, None, req_id)
        return new

    def _methods(self, op: str, req: dict, config: ServiceConfig) -> tuple[MethodConfig, ...]:
        """The methods after request ``req`` (ValueError: refused, and why)."""
        methods = list(config.methods)
        name = req.get("name")
        if op == "add":
            if len(methods) - len(self.configured) >= MAX_VARIANTS:
                raise ValueError(f"too many variants: at most {MAX_VARIANTS} run at once")
            params = req.get("params") or {}
            if not isinstance(params, dict):
                raise ValueError("params must be an object of PARAM: VALUE")
            new = MethodConfig(str(name), str(req.get("method")), params)
            if new.method not in estimators.METHODS:
                known = ", ".join(sorted(estimators.METHODS))
                raise ValueError(f"unknown method {new.method!r}; known: {known}")
            periods = [r.pipe.h for r in self.rigs.values() if r.pipe.h is not None]
            over = variant_refusal(new.method, params, periods)
            if over is not None:  # its cost times the rigs it would run on
                raise ValueError(f"variant {new.name!r}: {over}")
            return (*methods, new)
        if op == "remove":
            if name in self.configured:
                raise ValueError(f"{name!r} is a configured method, not a variant")
            if name not in {m.name for m in methods}:
                raise ValueError(f"no variant named {name!r}")
            return tuple(m for m in methods if m.name != name)
        raise ValueError(f"unknown op {op!r}: add, remove or list")

    def _apply(self, config: ServiceConfig) -> list[StreamWarning]:
        """Every rig and the recording run ``config``'s methods from now on; the
        warnings of the methods that cannot run."""
        warnings = []
        for rig in self.rigs.values():
            warnings += rig.pipe.set_methods(config.methods)
        self.recording.set_methods([m.name for m in config.methods])
        return warnings

    def answer(
        self, query, config: ServiceConfig, ok: bool, error: str | None = None, req_id=None
    ) -> None:
        """Reply to ``query`` with the outcome and the methods of ``config``; an answer to
        a request with an id is kept (it may be asked again)."""
        if req_id is not None:
            self._answers[req_id] = (ok, error)
            while len(self._answers) > VARIANT_ANSWERS_KEPT:
                self._answers.popitem(last=False)
        reply = {
            "ok": ok,
            "error": error,
            "member": self.member,
            "methods": [
                {
                    "name": m.name,
                    "method": m.method,
                    "params": m.params,
                    "variant": m.name not in self.configured,
                }
                for m in config.methods
            ],
        }
        try:
            query.reply(
                messages.variants_key(self.member, self.group),
                messages.encode_json(reply),
                encoding=zenoh.Encoding.APPLICATION_JSON,
            )
        except Exception as exc:  # noqa: BLE001 - the asker times out
            self.log(f"variants reply failed: {exc}")
