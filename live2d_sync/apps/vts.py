"""A VTube Studio plugin: the mouth injected through VTube Studio's public plugin API.

Message by message (apiName "VTubeStudioPublicAPI", apiVersion "1.0", a requestID each):

1. ``APIStateRequest``: is the API on, is this session already authenticated;
2. ``AuthenticationRequest`` with the token saved from an earlier run (in
   ``$XDG_CONFIG_HOME/live2d-sync/vts-token.json``, else ``~/.config/...``, keyed by VTS URL and
   plugin name); when there is none or VTS no longer accepts it, ``AuthenticationTokenRequest``
   (VTS shows its pop-up; the user allows or denies: APIError 50) and then the authentication;
3. with ``vowels``, ``ParameterCreationRequest`` for five custom parameters (one per vowel);
4. ``InjectParameterDataRequest`` (mode "set") at 60 Hz: the default input parameters
   ``MouthOpen`` (0..1) and ``MouthSmile`` (0..1, 0.5 neutral; VTS's default binding maps
   it onto ParamMouthForm -1..1), so every model moves with no setup, plus the vowels.

VTS lets a plugin's value go after a second without one, so sending at 60 Hz keeps control
for as long as this runs. A connection that drops (VTS restarted) is retried with backoff and
authenticated again with the saved token.
"""
from __future__ import annotations

import asyncio
import json
import os
import time
from pathlib import Path

from live2d_sync.engine.rigs import RigConfig

from .follow import FollowError, Log, Mouth

DEFAULT_URL = "ws://127.0.0.1:8001"
API_NAME = "VTubeStudioPublicAPI"
API_VERSION = "1.0"
PLUGIN_NAME = "live2d-sync"
PLUGIN_DEVELOPER = "live2d-sync"
# VTS's default input parameters: MouthOpen 0..1, MouthSmile 0..1 (0.5 is a neutral mouth).
MOUTH_OPEN_RANGE = (0.0, 1.0)
MOUTH_SMILE_RANGE = (0.0, 1.0)
# Custom parameters (names: 4-32 letters and digits, unique across plugins).
VOWEL_PARAMS = {"A": "Live2DSyncVowelA", "I": "Live2DSyncVowelI", "U": "Live2DSyncVowelU",
                "E": "Live2DSyncVowelE", "O": "Live2DSyncVowelO"}

# errorIDs this plugin can meet, named as in VTube Studio's ErrorID list.
ERRORS = {
    0: "InternalServerError", 1: "APIAccessDeactivated", 2: "JSONInvalid", 3: "APINameInvalid",
    4: "APIVersionInvalid", 5: "RequestIDInvalid", 6: "RequestTypeMissingOrEmpty", 7: "RequestTypeUnknown",
    8: "RequestRequiresAuthetication", 50: "TokenRequestDenied", 51: "TokenRequestCurrentlyOngoing",
    52: "TokenRequestPluginNameInvalid", 53: "TokenRequestDeveloperNameInvalid", 54: "TokenRequestPluginIconInvalid",
    100: "AuthenticationTokenMissing", 101: "AuthenticationPluginNameMissing", 102: "AuthenticationPluginDeveloperMissing",
    350: "CustomParamNameInvalid", 351: "CustomParamValuesInvalid", 352: "CustomParamAlreadyCreatedByOtherPlugin",
    353: "CustomParamExplanationTooLong", 354: "CustomParamDefaultParamNameNotAllowed",
    355: "CustomParamLimitPerPluginExceeded", 356: "CustomParamLimitTotalExceeded",
    450: "InjectDataNoDataProvided", 451: "InjectDataValueInvalid", 452: "InjectDataWeightInvalid",
    453: "InjectDataParamNameNotFound", 454: "InjectDataParamControlledByOtherPlugin", 455: "InjectDataModeUnknown",
}
DENIED = 50
ONGOING = 51
ACCESS_OFF = 1
NEEDS_AUTH = 8
PARAM_NOT_FOUND = 453
REFUSED_LINE = "VTube Studio refused the plugin: the user denied it in VTube Studio's pop-up"


class VTSRefused(FollowError):
    """VTube Studio will not let the plugin in (the user denied it): retrying would only ask again."""


class APIError(Exception):
    def __init__(self, error_id: int, message: str):
        super().__init__(f"VTube Studio API error {error_id} ({ERRORS.get(error_id, 'unknown')}): {message}")
        self.error_id = error_id
        self.vts_message = message


def live2d_config(config: RigConfig | None = None) -> RigConfig:
    """The live2d rig's config for VTS: both channels onto VTS's input ranges (a config's own
    ranges win)."""
    config = config or RigConfig()
    config.ranges = {"ParamMouthOpenY": MOUTH_OPEN_RANGE, "ParamMouthForm": MOUTH_SMILE_RANGE, **config.ranges}
    return config


# ----- the token file -----

def config_dir() -> Path:
    base = os.environ.get("XDG_CONFIG_HOME") or str(Path.home() / ".config")
    return Path(base) / "live2d-sync"


class TokenStore:
    """Tokens by VTS URL and plugin name, in one small JSON file readable only by the user."""

    def __init__(self, path: Path | None = None):
        self.path = Path(path) if path else config_dir() / "vts-token.json"

    @staticmethod
    def key(url: str, plugin: str) -> str:
        return f"{url.rstrip('/')}|{plugin}"

    def _read(self) -> dict:
        try:
            data = json.loads(self.path.read_text(encoding="utf-8"))
            return data if isinstance(data, dict) else {}
        except (OSError, ValueError):
            return {}

    def get(self, url: str, plugin: str = PLUGIN_NAME) -> str | None:
        v = self._read().get(self.key(url, plugin))
        return v if isinstance(v, str) and v else None

    def _write(self, data: dict) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.path.with_name(self.path.name + ".tmp")
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            json.dump(data, f, indent=1, sort_keys=True)
        os.replace(tmp, self.path)

    def put(self, url: str, token: str, plugin: str = PLUGIN_NAME) -> None:
        data = self._read()
        data[self.key(url, plugin)] = token
        self._write(data)

    def drop(self, url: str, plugin: str = PLUGIN_NAME) -> None:
        data = self._read()
        if data.pop(self.key(url, plugin), None) is not None:
            self._write(data)


# ----- the plugin -----

class VTSPlugin:
    """One VTube Studio connection at a time, reconnecting until ``stop``; ``send`` injects the
    mouth's newest values whenever the session is authenticated (and drops the tick otherwise)."""

    def __init__(self, mouth: Mouth, url: str = DEFAULT_URL, *, vowels: bool = False, face_found: bool = False,
                 tokens: TokenStore | None = None, log: Log = print, plugin: str = PLUGIN_NAME,
                 developer: str = PLUGIN_DEVELOPER, max_backoff_s: float = 5.0, request_timeout_s: float = 10.0):
        self.mouth = mouth
        self.url = url
        self.vowels = vowels
        self.face_found = face_found
        self.tokens = tokens or TokenStore()
        self.log = log
        self.plugin = plugin
        self.developer = developer
        self.max_backoff_s = max_backoff_s
        self.request_timeout_s = request_timeout_s
        self.ws = None
        self.ready = False
        self.sent = 0
        self.connections = 0
        self.token_requests = 0
        self._n = 0
        self._reported: set = set()
        self._pending: dict[str, asyncio.Future] = {}

    # -- messages --
    def _request(self, kind: str, data: dict | None = None, rid: str | None = None) -> dict:
        if rid is None:
            self._n += 1
            rid = f"l2ds-{self._n}"
        msg = {"apiName": API_NAME, "apiVersion": API_VERSION, "requestID": rid, "messageType": kind}
        if data is not None:
            msg["data"] = data
        return msg

    async def _call(self, kind: str, data: dict | None = None, timeout_s: float | None = None) -> dict:
        msg = self._request(kind, data)
        fut = asyncio.get_running_loop().create_future()
        self._pending[msg["requestID"]] = fut
        try:
            await self.ws.send_str(json.dumps(msg))
            reply = await asyncio.wait_for(fut, timeout_s or self.request_timeout_s)
        finally:
            self._pending.pop(msg["requestID"], None)
        if reply.get("messageType") == "APIError":
            d = reply.get("data") or {}
            raise APIError(int(d.get("errorID", -1)), str(d.get("message", "")))
        return reply.get("data") or {}

    def inject_message(self) -> dict:
        m = self.mouth
        values = [{"id": "MouthOpen", "value": round(m.value("live2d", "ParamMouthOpenY"), 4), "weight": 1.0},
                  {"id": "MouthSmile", "value": round(m.value("live2d", "ParamMouthForm"), 4), "weight": 1.0}]
        if self.vowels:
            values += [{"id": VOWEL_PARAMS[v], "value": round(m.value("vowels", v), 4), "weight": 1.0}
                       for v in VOWEL_PARAMS]
        return self._request("InjectParameterDataRequest",
                             {"faceFound": self.face_found, "mode": "set", "parameterValues": values}, rid="inject")

    async def send(self, now: float | None = None) -> None:
        if not self.ready or self.ws is None or self.ws.closed:
            return
        try:
            await self.ws.send_str(json.dumps(self.inject_message()))
            self.sent += 1
        except (ConnectionError, RuntimeError):
            self.ready = False

    # -- the session --
    def _report(self, key, line: str) -> None:
        """One line per distinct problem (not 60 a second)."""
        if key not in self._reported:
            self._reported.add(key)
            self.log(line)

    async def _reader(self) -> None:
        import aiohttp
        async for msg in self.ws:
            if msg.type != aiohttp.WSMsgType.TEXT and msg.type != aiohttp.WSMsgType.BINARY:
                break
            try:
                reply = json.loads(msg.data)
            except ValueError:
                continue
            fut = self._pending.get(reply.get("requestID"))
            if fut is not None and not fut.done():
                fut.set_result(reply)
                continue
            if reply.get("messageType") == "APIError":
                d = reply.get("data") or {}
                err = APIError(int(d.get("errorID", -1)), str(d.get("message", "")))
                self._report(("api", err.error_id), str(err))
                if err.error_id in (NEEDS_AUTH, DENIED, PARAM_NOT_FOUND):
                    # Lost the session (access revoked) or our parameters: start it again.
                    self.ready = False
                    await self.ws.close()
                    return

    async def _authenticate(self) -> None:
        state = await self._call("APIStateRequest")
        if state.get("currentSessionAuthenticated"):
            return
        token = self.tokens.get(self.url, self.plugin)
        if token:
            auth = await self._call("AuthenticationRequest", {"pluginName": self.plugin, "pluginDeveloper": self.developer,
                                                              "authenticationToken": token})
            if auth.get("authenticated"):
                return
            self.log("VTube Studio no longer accepts the saved token; asking for a new one")
            self.tokens.drop(self.url, self.plugin)
        self.log("VTube Studio: allow the plugin \"live2d-sync\" in VTube Studio's pop-up")
        while True:
            self.token_requests += 1
            try:
                # The user has all the time they need to answer the pop-up.
                got = await self._call("AuthenticationTokenRequest",
                                       {"pluginName": self.plugin, "pluginDeveloper": self.developer}, timeout_s=600.0)
                break
            except APIError as e:
                if e.error_id == DENIED:
                    raise VTSRefused(REFUSED_LINE) from None
                if e.error_id == ONGOING:
                    await asyncio.sleep(1.0)
                    continue
                raise
        token = str(got.get("authenticationToken", ""))
        auth = await self._call("AuthenticationRequest", {"pluginName": self.plugin, "pluginDeveloper": self.developer,
                                                          "authenticationToken": token})
        if not auth.get("authenticated"):
            raise VTSRefused(f"VTube Studio refused the plugin's new token: {auth.get('reason', 'no reason given')}")
        self.tokens.put(self.url, token, self.plugin)

    async def _create_parameters(self) -> None:
        for v, name in VOWEL_PARAMS.items():
            try:
                await self._call("ParameterCreationRequest", {
                    "parameterName": name, "explanation": f"live2d-sync lip sync: vowel {v} (0..1)",
                    "min": 0.0, "max": 1.0, "defaultValue": 0.0})
            except APIError as e:
                self._report(("create", e.error_id), f"cannot create the vowel parameters: {e}")
                raise

    async def _session(self, session, stop: asyncio.Event) -> None:
        async with session.ws_connect(self.url, heartbeat=None, max_msg_size=0) as ws:
            self.ws = ws
            self.connections += 1
            reader = asyncio.ensure_future(self._reader())
            try:
                await self._authenticate()
                if self.vowels:
                    await self._create_parameters()
                self.ready = True
                self._reported = {k for k in self._reported if k[0] != "down"}
                self.log(f"VTube Studio at {self.url}: authenticated, driving MouthOpen/MouthSmile"
                         + (" and the vowel parameters" if self.vowels else "") + " at 60 Hz")
                stopper = asyncio.ensure_future(stop.wait())
                await asyncio.wait({reader, stopper}, return_when=asyncio.FIRST_COMPLETED)
                stopper.cancel()
            finally:
                self.ready = False
                reader.cancel()
                for f in self._pending.values():
                    f.cancel()
                self._pending.clear()

    async def run(self, stop: asyncio.Event) -> None:
        import aiohttp
        backoff = 0.25
        async with aiohttp.ClientSession() as session:
            while not stop.is_set():
                started = time.monotonic()
                try:
                    await self._session(session, stop)
                    if not stop.is_set():
                        self._report(("down", "closed"), f"VTube Studio closed the connection; reconnecting")
                except VTSRefused:
                    raise
                except APIError as e:
                    if e.error_id == ACCESS_OFF:
                        self._report(("api", 1), "VTube Studio's plugin API is off: turn on \"Allow Plugin API "
                                                 "access\" in VTube Studio's settings")
                    else:
                        self._report(("api", e.error_id), str(e))
                except (aiohttp.ClientError, OSError, asyncio.TimeoutError, asyncio.CancelledError) as e:
                    if isinstance(e, asyncio.CancelledError) and stop.is_set():
                        return
                    if isinstance(e, asyncio.CancelledError):
                        raise
                    self._report(("down", "connect"), f"cannot reach VTube Studio at {self.url} ({type(e).__name__}); "
                                 "is it running with \"Allow Plugin API access\" on, on this port? retrying")
                if stop.is_set():
                    return
                if time.monotonic() - started > 5.0:
                    backoff = 0.25  # it had been up a while: this is a new outage
                try:
                    await asyncio.wait_for(stop.wait(), backoff)
                except asyncio.TimeoutError:
                    pass
                backoff = min(backoff * 2, self.max_backoff_s)
