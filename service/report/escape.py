"""Untrusted text (class labels, shape and dataset names, descriptor NAMEs) as Markdown that renders as itself.

``inline_text`` backslash-escapes what CommonMark would otherwise turn into something else: a link or image
(``](`` -> ``]\\(``: ``[text](https://example.org/x)`` stays text), an autolink or tag (``<``), emphasis (``*``, and
``_`` at a word boundary: ``dino_ske`` needs no escape), a code span (`````), an entity (``&``) and a backslash;
a line break becomes a space. Both report.md and the dashboard's rendering of it (``service.report.html``) read
the result as the original text.
"""

from __future__ import annotations

import re
from typing import Any

_SPECIAL = re.compile(r"[*`<&]|(?<![A-Za-z0-9])_|_(?![A-Za-z0-9])")


def inline_text(value: Any) -> str:
    """``value`` as Markdown inline text that renders as exactly ``str(value)`` (line breaks as spaces)."""
    text = str(value).replace("\\", "\\\\")
    text = _SPECIAL.sub(lambda m: "\\" + m.group(), text).replace("](", "]\\(")
    return " ".join(text.splitlines())
