"""The operator's station: ``pbd-robot serve``, a local authenticated web service and page
for teach, check, rehearse and replay.

- :mod:`.auth` — the guard in front of everything (token, session cookie, Origin, Host);
- :mod:`.storage` — SQLite index (WAL, migrations) over plain files under ``--data``;
- :mod:`.service` — the state machine and jobs over the library's stages;
- :mod:`.live` — the live view (annotated frames on demand) and the reachability light;
- :mod:`.app` — the FastAPI application (JSON API, WebSockets, the page in ``static/``).

Its dependencies are an optional extra: ``pip install 'pbd-robot[serve]'``.
"""

from __future__ import annotations

EXTRA_HINT = ("pbd-robot serve needs the 'serve' extra (FastAPI, uvicorn, websockets): "
              "python3 -m pip install 'pbd-robot[serve]' (in a checkout: python3 -m pip install '.[serve]')")


def missing_dependencies() -> list[str]:
    """Names of the serve extra's packages that cannot be imported."""
    import importlib.util
    return [m for m in ("fastapi", "uvicorn", "websockets") if importlib.util.find_spec(m) is None]
