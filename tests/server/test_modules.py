"""The server package's public surface and its settings (no server started here)."""

from __future__ import annotations

import importlib
import pkgutil
from pathlib import Path

import pytest

from bbw import server
from bbw.server.errors import NotFoundError
from bbw.server.records import Status
from bbw.server.settings import Settings
from bbw.server.store import Store, check_id, new_id

#: Modules of the server package (the console script is the CLI's).
MODULES = sorted(
    name for _, name, _ in pkgutil.walk_packages(server.__path__, prefix="bbw.server.")
    if name != "bbw.server.cli"
)


@pytest.mark.parametrize("name", MODULES)
def test_every_module_lists_its_public_surface(name: str) -> None:
    module = importlib.import_module(name)
    exported = getattr(module, "__all__", None)
    assert exported is not None, f"{name} has no __all__"
    for member in exported:
        assert hasattr(module, member), f"{name}.__all__ names missing {member!r}"
    if name.startswith("bbw.server.routes."):
        return  # route handlers are reached through the router, not imported
    public = {
        k for k, v in vars(module).items()
        if not k.startswith("_") and getattr(v, "__module__", None) == name
        and callable(v)
    }
    assert public <= set(exported), f"{name}: public but not in __all__: {public - set(exported)}"


def test_settings_come_from_bbw_variables(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("BBW_PORT", "8123")
    monkeypatch.setenv("BBW_CORS_ORIGINS", "http://a.example, http://b.example")
    monkeypatch.setenv("BBW_API_TOKEN", "")
    settings = Settings()
    assert settings.port == 8123 and settings.host == "127.0.0.1"
    assert settings.cors_origins == ["http://a.example", "http://b.example"]
    assert settings.token() is None and settings.max_upload_bytes == 50 * 2**20
    monkeypatch.setenv("BBW_CORS_ORIGINS", '["http://c.example"]')
    monkeypatch.setenv("BBW_API_TOKEN", "tok-7f3a")
    settings = Settings()
    assert settings.cors_origins == ["http://c.example"] and settings.token() == "tok-7f3a"
    assert "tok-7f3a" not in repr(settings)  # the token is a secret


def test_store_recovers_work_left_running(tmp_path: Path) -> None:
    store = Store(tmp_path)
    row = store.create_session(scenario="step", lap_id=None, live=False, request_set={},
                               overrides={})
    store.mark_session_running(row.id)
    store.close()
    again = Store(tmp_path)
    assert again.recover() == {"sessions": 1, "batches": 0, "batch_runs": 0}
    recovered = again.get_session(row.id)
    assert recovered.status == Status.INTERRUPTED
    assert recovered.error is not None and "server stopped" in recovered.error
    assert again.integrity_check() == "ok"
    assert check_id("session", new_id())
    with pytest.raises(NotFoundError, match="no session"):
        again.session_file("../x", "telemetry.mcap")
    again.close()
