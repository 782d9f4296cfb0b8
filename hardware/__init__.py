"""Device interfaces of the IMPEP head and the lab, their real drivers and simulated twins.

One interface per device kind (IMU, stereo camera pair, binaural audio input, response keys,
eye tracker, pan-tilt head) in :mod:`impep.hardware.interfaces`; real drivers beside them (Xsens MT
binary protocol, HID keys, OpenCV cameras, PortAudio capture, the head controller) and the
simulated head of :mod:`impep.hardware.sim`, driven by :mod:`impep.stimuli.vr`; byte-level
emulators of the serial devices on pseudo-terminals in :mod:`impep.hardware.emulators`. A backend
whose library cannot load is skipped with the reason. Imports only :mod:`models` and :mod:`stimuli`.
"""
