import json

from proto.session import zenoh_config
from proto.settings import ZenohSettings


def test_a_connecting_side_retries_quickly_up_to_its_ceiling():
    settings = ZenohSettings(connect=["tcp/127.0.0.1:7447"], connect_retry_max_ms=800)
    retry = json.loads(zenoh_config(settings).get_json("connect/retry"))
    assert retry == {"period_init_ms": 100, "period_max_ms": 800, "period_increase_factor": 2}


def test_a_listening_side_keeps_zenohs_retry():
    settings = ZenohSettings(listen=["tcp/127.0.0.1:7447"])
    assert json.loads(zenoh_config(settings).get_json("connect/retry")) is None
