"""Live drivers for other avatar apps: VTube Studio (its plugin API) and VMC receivers
(VSeeFace, Warudo, VNyan, ...), fed by a server's room or by the engine in-process.

- :mod:`.follow`: where the frames come from (a room of a running server, the microphone, a
  file paced in real time) and the 60 Hz ticker that holds the newest frame's rig values.
- :mod:`.vts`: the VTube Studio plugin (authentication, token file, parameter injection).
- :mod:`.vmc`: VMC blendshapes over OSC/UDP.
- :mod:`.cli`: the ``live2d-sync vts`` and ``live2d-sync vmc`` commands.

May import the engine, the server package (its client helpers) and top-level modules; the
engine imports nothing from here.
"""
