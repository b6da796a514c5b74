"""Method variants of a running service group (`derivscope variant add|remove|list`).

A variant is one more estimator every member runs on every rig from its next batch on,
published, scored and recorded like a configured method (and removed the same way).
The request goes to every member's ``derivscope/service/<group>/member/<name>/variants``
queryable; each member checks it as ``serve --param`` would and answers for itself. A
member present (by its token) that did not answer is asked again with the same request
``id``: a member that applied it already gives its first answer again.
"""

from __future__ import annotations

import json
import uuid

from ..core import messages, zenoh_session


def ask(session, group: str, req: dict, timeout: float) -> list[dict]:
    """Every member's answer to ``req`` (each answers for itself), by member name."""
    req = {**req, "id": req.get("id") or uuid.uuid4().hex}  # a member asked twice applies once
    return zenoh_session.ask_members(
        session,
        group,
        messages.group_variants_keys(group),
        lambda name: messages.variants_key(name, group),
        "member",
        timeout,
        json.dumps(req).encode(),
    )
