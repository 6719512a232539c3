"""Event I/O: raw event streams in, :class:`Events` chunks out.

``container`` holds the :class:`Events` array container (int64 microseconds, polarity
0 = negative / 1 = positive); ``readers`` streams recordings from files (npz, npy, HDF5,
AEDAT4, EVT 2.0, text) in bounded chunks; ``live`` reads a live ``tcp://`` stream;
``synthetic`` generates the demo's event-camera traverses in the Brisbane-Event-VPR layout.
"""

from eventgem_jax.events.container import TIME_UNITS, Events

__all__ = ["TIME_UNITS", "Events"]
