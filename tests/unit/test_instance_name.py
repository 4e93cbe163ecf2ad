"""Instance ids: ``{host}`` becomes the host's name (compose replicas), a bad id is refused naming it."""

from __future__ import annotations

import socket

import pytest

from common.config import ConfigError
from common.runtime import default_instance, instance_name


def test_host_in_an_instance_id_is_this_hosts_name_made_a_valid_chunk(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(socket, "gethostname", lambda: "3f2a9c.local")
    assert instance_name("analyzer-{host}") == "analyzer-3f2a9c-local"
    assert instance_name("an0") == "an0"
    assert instance_name("") == default_instance()


def test_an_instance_id_that_is_no_key_chunk_is_refused_naming_the_setting() -> None:
    with pytest.raises(ConfigError, match=r"bus.instance 'a/b'"):
        instance_name("a/b")
    with pytest.raises(ConfigError, match="instance"):
        instance_name("x" * 65)  # longer than a name may be
