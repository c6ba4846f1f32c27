"""zenoh's own configuration as robotd hands it over (the config's `zenoh:` section, `listen --zenoh FILE` and
`--connect`), and zenoh's errors as one sentence a person can read.

zenoh raises a single exception type whose text is Rust's: debug dumps (`Json5Err(Message { msg: ... })`) and
the source file of every layer it passed (`at /root/.cargo/.../endpoint.rs:615.`). `describe` keeps the message
and drops the rest, so that every command reports zenoh's complaint the same way.
"""

from __future__ import annotations

import json
import re
from typing import Any

from robotd.errors import ConfigError

_JSON5_ERR = re.compile(r'Json5Err\(Message \{ msg: "(?P<msg>.*?)", location: (?:Some\(Location \{[^}]*\}\)|None) \}\)')
_RUST_SOURCE = re.compile(r"\s*\bat \S+\.rs:\d+\.?")
_SINGLE = re.compile(r"\bSingle\((?P<endpoint>[^()]*)\)")


def describe(error: BaseException) -> str:
    """zenoh's complaint in plain words, on one line, without Rust debug dumps or source paths."""
    text = str(error) or type(error).__name__
    text = _JSON5_ERR.sub(lambda m: m["msg"].replace('\\"', '"'), text)
    text = _RUST_SOURCE.sub("", text)
    text = _SINGLE.sub(lambda m: m["endpoint"], text)
    text = " ".join(text.split())
    return text.rstrip(" .!") or type(error).__name__


def from_section(section: dict[str, Any], source: str = "config"):
    """A zenoh.Config from robotd's `zenoh:` section, without opening a session; ConfigError when zenoh refuses
    it. `run` and `check-config` both come through here, so check-config refuses what run would."""
    import zenoh

    try:
        text = json.dumps(section, allow_nan=False)
    except (TypeError, ValueError) as e:  # YAML allows dates, odd keys, NaN: none of them is JSON5 for zenoh
        what = f"{source}: 'zenoh': cannot be handed to zenoh ({e})"
        raise ConfigError(f"{what}; write it with plain JSON values") from None
    try:
        return zenoh.Config.from_json5(text)
    except Exception as e:  # zenoh.ZError, for unknown keys, wrong types and malformed endpoints alike
        what = f"{source}: 'zenoh': zenoh rejects it: {describe(e)}"
        raise ConfigError(f"{what}; see zenoh's DEFAULT_CONFIG.json5 for its keys") from None
