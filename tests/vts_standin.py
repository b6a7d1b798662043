"""A stand-in for VTube Studio's plugin API (websocket), for tests: it answers the requests the
plugin sends the way the published API does, message by message, and records what it got.

APIStateRequest; AuthenticationTokenRequest (allow, or deny with APIError 50); AuthenticationRequest
(valid token or not); ParameterCreationRequest; InjectParameterDataRequest (parameters must
exist, values within -1000000..1000000, weight 0..1, mode set/add, only once authenticated:
APIError 8 before); anything else: APIError 7. Runs on its own thread and loop; ``stop()`` and
``start()`` again keep the port, as a restarted VTube Studio does.
"""
from __future__ import annotations

import asyncio
import json
import threading
import time
import uuid
from concurrent.futures import Future

DEFAULT_PARAMETERS = {"MouthOpen": (0.0, 1.0, 0.0), "MouthSmile": (0.0, 1.0, 0.0), "FaceAngleX": (-30.0, 30.0, 0.0),
                      "MouthX": (-1.0, 1.0, 0.0), "EyeOpenLeft": (0.0, 1.0, 1.0), "EyeOpenRight": (0.0, 1.0, 1.0)}


class VTSStandIn:
    def __init__(self, deny: bool = False):
        self.deny = deny
        self.port = 0
        self.tokens: set[str] = set()        # tokens issued and not revoked
        self.custom: dict[str, tuple] = {}
        self.token_requests = 0
        self.auth_requests: list[bool] = []
        self.connections = 0
        self.injections: list[tuple[float, dict]] = []   # (perf_counter, {id: value})
        self.errors: list[int] = []                      # errorIDs sent
        self.requests: list[str] = []                    # messageTypes in order
        self._loop = None
        self._thread = None
        self._server = None

    # -- lifecycle --
    def start(self) -> "VTSStandIn":
        started: Future = Future()

        def main():
            loop = asyncio.new_event_loop()
            self._loop = loop
            asyncio.set_event_loop(loop)

            async def up():
                from websockets.asyncio.server import serve
                self._server = await serve(self._handle, "127.0.0.1", self.port)
                self.port = self._server.sockets[0].getsockname()[1]

            try:
                loop.run_until_complete(up())
            except BaseException as e:
                started.set_exception(e)
                return
            started.set_result(None)
            loop.run_forever()
            self._server.close()
            loop.run_until_complete(self._server.wait_closed())
            loop.close()

        self._thread = threading.Thread(target=main, daemon=True, name="vts-standin")
        self._thread.start()
        started.result(10)
        return self

    def stop(self) -> None:
        if self._loop and self._thread and self._thread.is_alive():
            self._loop.call_soon_threadsafe(self._loop.stop)
            self._thread.join(10)

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.stop()

    @property
    def url(self) -> str:
        return f"ws://127.0.0.1:{self.port}"

    def revoke_all(self) -> None:
        self.tokens.clear()

    # -- the API --
    @staticmethod
    def _reply(req: dict, kind: str, data: dict | None = None) -> str:
        return json.dumps({"apiName": "VTubeStudioPublicAPI", "apiVersion": "1.0", "timestamp": int(time.time() * 1000),
                           "messageType": kind, "requestID": req.get("requestID") or str(uuid.uuid4()),
                           "data": data or {}})

    def _error(self, req: dict, error_id: int, message: str) -> str:
        self.errors.append(error_id)
        return self._reply(req, "APIError", {"errorID": error_id, "message": message})

    async def _handle(self, ws) -> None:
        self.connections += 1
        session = {"authenticated": False, "plugin": None}
        try:
            async for raw in ws:
                try:
                    req = json.loads(raw)
                except ValueError:
                    await ws.send(self._error({}, 2, "JSON invalid"))
                    continue
                await ws.send(self._answer(req, session))
        except Exception:
            pass

    def _answer(self, req: dict, s: dict) -> str:
        if req.get("apiName") != "VTubeStudioPublicAPI":
            return self._error(req, 3, "apiName invalid")
        if req.get("apiVersion") != "1.0":
            return self._error(req, 4, "apiVersion invalid")
        rid = req.get("requestID")
        if rid is not None and not (isinstance(rid, str) and 1 <= len(rid) <= 64 and rid.isascii()):
            return self._error(req, 5, "requestID invalid")
        kind = req.get("messageType")
        if not kind:
            return self._error(req, 6, "messageType missing")
        self.requests.append(kind)
        d = req.get("data") or {}
        if kind == "APIStateRequest":
            return self._reply(req, "APIStateResponse", {"active": True, "vTubeStudioVersion": "1.28.0",
                                                         "currentSessionAuthenticated": s["authenticated"]})
        if kind == "AuthenticationTokenRequest":
            self.token_requests += 1
            name, dev = d.get("pluginName", ""), d.get("pluginDeveloper", "")
            if not 3 <= len(name) <= 32:
                return self._error(req, 52, "plugin name invalid")
            if not 3 <= len(dev) <= 32:
                return self._error(req, 53, "developer name invalid")
            if self.deny:
                return self._error(req, 50, "User has denied API access for your plugin.")
            token = uuid.uuid4().hex
            self.tokens.add(token)
            return self._reply(req, "AuthenticationTokenResponse", {"authenticationToken": token})
        if kind == "AuthenticationRequest":
            if not d.get("authenticationToken"):
                return self._error(req, 100, "token missing")
            if not d.get("pluginName"):
                return self._error(req, 101, "plugin name missing")
            if not d.get("pluginDeveloper"):
                return self._error(req, 102, "developer missing")
            ok = d["authenticationToken"] in self.tokens
            self.auth_requests.append(ok)
            s["authenticated"] = ok
            s["plugin"] = d["pluginName"] if ok else None
            return self._reply(req, "AuthenticationResponse", {
                "authenticated": ok, "reason": "Token valid." if ok else "Token invalid or revoked."})
        if not s["authenticated"]:
            return self._error(req, 8, "This request requires authentication.")
        if kind == "ParameterCreationRequest":
            name = d.get("parameterName", "")
            if not (isinstance(name, str) and 4 <= len(name) <= 32 and name.isalnum()):
                return self._error(req, 350, "parameter name invalid")
            if name in DEFAULT_PARAMETERS:
                return self._error(req, 354, "default parameter names are not allowed")
            vals = [d.get(k) for k in ("min", "max", "defaultValue")]
            if not all(isinstance(v, (int, float)) and -1e6 <= v <= 1e6 for v in vals):
                return self._error(req, 351, "min/max/default invalid")
            if len(d.get("explanation", "")) >= 256:
                return self._error(req, 353, "explanation too long")
            self.custom[name] = tuple(vals)
            return self._reply(req, "ParameterCreationResponse", {"parameterName": name})
        if kind == "InjectParameterDataRequest":
            values = d.get("parameterValues")
            if not values:
                return self._error(req, 450, "no data")
            mode = d.get("mode", "set")
            if mode not in ("set", "add"):
                return self._error(req, 455, "mode unknown")
            got = {}
            for pv in values:
                pid = pv.get("id")
                if pid not in DEFAULT_PARAMETERS and pid not in self.custom:
                    return self._error(req, 453, f"parameter {pid} not found")
                v = pv.get("value")
                if not isinstance(v, (int, float)) or not -1e6 <= v <= 1e6:
                    return self._error(req, 451, f"value of {pid} invalid")
                w = pv.get("weight", 1.0)
                if not isinstance(w, (int, float)) or not 0 <= w <= 1:
                    return self._error(req, 452, f"weight of {pid} invalid")
                got[pid] = float(v)
            self.injections.append((time.perf_counter(), got))
            return self._reply(req, "InjectParameterDataResponse", {})
        return self._error(req, 7, f"unknown request type {kind}")
