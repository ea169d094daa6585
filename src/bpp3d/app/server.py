"""``bpp3d app``: the web viewer, the packing game and its statistics (FastAPI).

Pages (static files in ``static/``, 3D drawing with plotly's bundled JavaScript, served from
the installed ``plotly`` package — nothing is fetched from the internet):

- ``/viewer``: a placements file (``evaluate --save-placements``) or a live pallet of the
  planning service, in 3D, step by step;
- ``/play``: the game; ``/stats``: AI wins, human wins, evens and both utilization
  distributions (figure 8d).

API (JSON; errors are ``{"detail": message}`` with a 4xx status):
``GET /api/health``, ``POST /api/placements`` (the file's text as the body),
``GET /api/live/{pallet}``, ``POST /api/games``, ``GET /api/games/{id}``,
``POST /api/games/{id}/move``, ``GET /api/games/{id}/record``, ``GET /api/stats``.
"""

from __future__ import annotations

import contextlib
import os
from importlib import resources
from pathlib import Path

from fastapi import FastAPI, HTTPException, Request
from fastapi.responses import FileResponse, JSONResponse, RedirectResponse

from bpp3d.app.games import GameError, GameStore, default_policy

MAX_UPLOAD = 20 * 1024 * 1024
STATIC = Path(str(resources.files("bpp3d") / "app" / "static"))
PAGES = ("viewer", "play", "stats")


def plotly_js() -> Path:
    import plotly

    return Path(plotly.__file__).parent / "package_data" / "plotly.min.js"


def create_app(db: str, service: str | None = None) -> FastAPI:
    store = GameStore(db)

    @contextlib.asynccontextmanager
    async def lifespan(app):
        yield
        store.close()

    app = FastAPI(title="bpp3d", docs_url=None, redoc_url=None, lifespan=lifespan)
    app.state.store = store

    @app.exception_handler(GameError)
    async def _game_error(request, exc: GameError):
        return JSONResponse({"detail": str(exc)}, status_code=exc.status)

    @app.get("/")
    def index():
        return RedirectResponse("/play")

    @app.get("/api/health")
    def health():
        return {"ok": True}

    for page in PAGES:
        app.add_api_route(f"/{page}", (lambda p: lambda: FileResponse(STATIC / f"{p}.html"))(page),
                          methods=["GET"], include_in_schema=False)

    @app.get("/static/plotly.min.js", include_in_schema=False)
    def plotly_file():
        return FileResponse(plotly_js(), media_type="application/javascript")

    @app.get("/static/{name}", include_in_schema=False)
    def static(name: str):
        f = STATIC / name
        if "/" in name or name.startswith(".") or not f.is_file():
            raise HTTPException(404, f"no static file {name!r}")
        return FileResponse(f)

    # -- viewer --------------------------------------------------------------------------
    @app.post("/api/placements")
    async def placements(request: Request):
        from bpp3d.stability.physics import PlacementError, parse_placements_jsonl

        body = await request.body()
        if len(body) > MAX_UPLOAD:
            raise HTTPException(413, f"file over {MAX_UPLOAD // 2**20} MiB")
        try:
            text = body.decode("utf-8")
        except UnicodeDecodeError:
            raise HTTPException(400, "not a text file: expected JSON lines") from None
        name = request.headers.get("x-filename", "upload")[:100]
        try:
            recs = parse_placements_jsonl(text.splitlines(), name)
        except PlacementError as e:
            raise HTTPException(400, str(e)) from None
        if not recs:
            raise HTTPException(400, f"{name}: no bins in the file")
        return {"bins": [{"bin": list(r["bin"]), "placements": r["placements"],
                          "utilization": _util(r)} for r in recs]}

    @app.get("/api/live/{pallet}")
    def live(pallet: str):
        from bpp3d.service.client import ServiceClient, ServiceError, parse_address

        if not service:
            raise HTTPException(404, "no planning service configured (start the app with "
                                     "--service HOST:PORT)")
        host, port = parse_address(service)
        try:
            with ServiceClient(host, port, timeout=5) as c:
                st = c.call("status", pallet=pallet)
        except ServiceError as e:
            raise HTTPException(404 if e.code == "no_pallet" else 400, str(e)) from None
        except OSError as e:
            raise HTTPException(502, str(e)) from None
        return {"bins": [{"bin": st["bin_cm"], "utilization": st["utilization"],
                          "placements": [{"pos": b["pos_cm"], "size": b["size_cm"],
                                          "item": b["item_cm"], "orientation": b["orientation"],
                                          **{k: b[k] for k in ("kg", "max_load_kg") if k in b}}
                                         for b in st["boxes"]]}]}

    # -- game ----------------------------------------------------------------------------
    @app.post("/api/games")
    async def new_game(request: Request):
        req = await _json(request)
        g = store.new(req.get("player", ""), _int(req, "resolution", 10),
                      _int(req, "lookahead", 1), _int(req, "seed", None),
                      _int(req, "length", None), req.get("policy") or None)
        return g.state()

    @app.get("/api/games/{gid}")
    def get_game(gid: str):
        return store.get(gid).state()

    @app.post("/api/games/{gid}/move")
    async def move(gid: str, request: Request):
        req = await _json(request)
        g = store.move(gid, req.get("o"), req.get("x"), req.get("y"))
        return g.state()

    @app.get("/api/games/{gid}/record")
    def record(gid: str):
        return store.record(gid)

    @app.get("/api/policies")
    def policies():
        """The AI opponents: the shipped models, then the heuristics."""
        from bpp3d.agents.registry import policy_names, pretrained_names

        return {"policies": pretrained_names() + policy_names(), "default": {
            str(R): default_policy(R) for R in (10, 20, 50, 100)}}

    @app.get("/api/stats")
    def stats():
        return store.stats()

    return app


def _util(rec) -> float:
    L, W, H = rec["bin"]
    if "utilization" in rec and isinstance(rec["utilization"], (int, float)):
        return float(rec["utilization"])
    return sum(p["size"][0] * p["size"][1] * p["size"][2] for p in rec["placements"]) / (L * W * H)


async def _json(request: Request) -> dict:
    import json

    try:
        req = json.loads(await request.body() or b"{}")
    except (json.JSONDecodeError, UnicodeDecodeError):
        raise HTTPException(400, "the request body is not JSON") from None
    if not isinstance(req, dict):
        raise HTTPException(400, "the request body must be a JSON object")
    return req


def _int(req: dict, key: str, default):
    v = req.get(key, default)
    if v is None or v == "":
        return default
    if isinstance(v, bool):
        raise GameError(422, f"{key} must be an integer")
    try:
        f = float(v)
    except (TypeError, ValueError):
        raise GameError(422, f"{key} must be an integer, got {v!r}") from None
    if f != int(f):
        raise GameError(422, f"{key} must be an integer, got {v!r}")
    return int(f)


def run(host: str = "127.0.0.1", port: int = 8000, db: str | None = None,
        service: str | None = None) -> None:
    import uvicorn

    db = db or os.path.join(os.getcwd(), "bpp3d-games.db")
    uvicorn.run(create_app(db, service), host=host, port=port, log_level="warning")
