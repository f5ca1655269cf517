"""The one Zenoh config builder: `ZenohSettings` -> an open session, for both sides.

The learner's (`services.transport`) and the workers' (`workers.transport`) sessions, the
router and `pigps status` all open theirs here, so a setting means the same everywhere.
"""

from __future__ import annotations

import zenoh

from proto.settings import ZenohSettings


def zenoh_config(settings: ZenohSettings) -> zenoh.Config:
    """The JSON5 file of `settings.config_file` (TLS, users, ACL), if any, with the
    settings' own fields applied on top."""
    if settings.config_file is not None:
        conf = zenoh.Config.from_file(str(settings.config_file))
    else:
        conf = zenoh.Config()
    for key, value in settings.items():
        conf.insert_json5(key, value)
    return conf


def open_session(settings: ZenohSettings) -> zenoh.Session:
    return zenoh.open(zenoh_config(settings))
