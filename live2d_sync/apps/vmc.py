"""VMC protocol sender: the mouth's blendshapes over OSC/UDP to VSeeFace, Warudo, VNyan, ...

Each tick sends ``/VMC/Ext/Blend/Val`` (string name, float value) for every shape, then
``/VMC/Ext/Blend/Apply``; by default all of them in one OSC bundle (the VMC protocol allows
bundles and its receivers take them; ``bundle=False`` sends them as single messages, in the
same order). Names: ``vrm0`` (A I U E O, VRM 0.x presets), ``vrm1`` (aa ih ou ee oh, VRM 1.0
expressions) or ``arkit`` (the arkit rig's mouth blendshapes: jawOpen, mouthClose, ...; for
Perfect Sync avatars). Values are 0..1.
"""
from __future__ import annotations

from live2d_sync.engine.rigs import RigConfig, vowel_names

from .follow import Mouth

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 39539            # the VMC protocol's receiver port (VSeeFace, Warudo, VNyan's default)
NAME_STYLES = ("vrm0", "vrm1", "arkit")
VAL = "/VMC/Ext/Blend/Val"
APPLY = "/VMC/Ext/Blend/Apply"


def rig_of(names: str) -> str:
    if names not in NAME_STYLES:
        raise ValueError(f"unknown shape names {names!r} (choose one of {', '.join(NAME_STYLES)})")
    return "arkit" if names == "arkit" else "vowels"


def config_for(names: str, config: RigConfig | None = None) -> RigConfig:
    """The rig config that gives the shapes the style's names (a config's own names win)."""
    rig = rig_of(names)
    config = config or RigConfig(source="")
    if rig == "vowels" and not config.names_style:
        config.names_style = names
    return config


class VMCSender:
    """Sends one frame of blendshapes per call; ``sent`` counts the ticks."""

    def __init__(self, mouth: Mouth, host: str = DEFAULT_HOST, port: int = DEFAULT_PORT,
                 names: str = "vrm0", bundle: bool = True):
        from pythonosc import udp_client
        self.mouth = mouth
        self.rig = rig_of(names)
        self.names_style = names
        self.bundle = bundle
        self.client = udp_client.UDPClient(host, port)
        self.sent = 0
        self.errors = 0

    def shape_names(self) -> list[str]:
        return self.mouth.names(self.rig)

    def packet(self):
        from pythonosc import osc_bundle_builder, osc_message_builder
        msgs = []
        for name, v in zip(self.mouth.names(self.rig), self.mouth.values[self.rig]):
            m = osc_message_builder.OscMessageBuilder(address=VAL)
            m.add_arg(name, "s")
            m.add_arg(float(min(1.0, max(0.0, v))), "f")
            msgs.append(m.build())
        msgs.append(osc_message_builder.OscMessageBuilder(address=APPLY).build())
        if not self.bundle:
            return msgs
        b = osc_bundle_builder.OscBundleBuilder(osc_bundle_builder.IMMEDIATELY)
        for m in msgs:
            b.add_content(m)
        return [b.build()]

    def send(self, now: float | None = None) -> None:
        try:
            for p in self.packet():
                self.client.send(p)
        except OSError:
            # UDP: a receiver that is not running yet is not an error (ICMP refusals surface here).
            self.errors += 1
            return
        self.sent += 1
