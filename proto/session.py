"""The one Zenoh config builder: `ZenohSettings` -> an open session, for both sides.

The learner's (`services.transport`) and the workers' (`workers.transport`) sessions, the
router and `pigps status` all open theirs here, so a setting means the same everywhere.
"""

from __future__ import annotations

import json

import zenoh

from proto.settings import ZenohSettings


def zenoh_config(settings: ZenohSettings) -> zenoh.Config:
    """The JSON5 file of `settings.config_file` (TLS, users, ACL), if any, with the
    settings' own fields applied on top, then those of `settings.credentials_file`."""
    if settings.config_file is not None:
        conf = zenoh.Config.from_file(str(settings.config_file))
    else:
        conf = zenoh.Config()
    for key, value in settings.items():
        conf.insert_json5(key, value)
    if settings.credentials_file is not None:
        try:
            overlay = json.loads(settings.credentials_file.read_text())
        except (OSError, ValueError) as exc:
            raise ValueError(f"credentials file {settings.credentials_file}: {exc}") from None
        if not isinstance(overlay, dict):
            raise ValueError(f"credentials file {settings.credentials_file}: not a JSON map")
        for key, value in overlay.items():
            auth = value if key == "transport/auth/usrpwd" and isinstance(value, dict) else {}
            if "dictionary_file" in auth:  # relative to the file: a bundle may be moved
                path = settings.credentials_file.parent / str(auth["dictionary_file"])
                value = {**auth, "dictionary_file": str(path.resolve())}
            conf.insert_json5(key, json.dumps(value))
    return conf


def open_session(settings: ZenohSettings) -> zenoh.Session:
    return zenoh.open(zenoh_config(settings))
