"""Event I/O: raw event streams in, :class:`Events` chunks out.

``container`` holds the :class:`Events` array container (int64 microseconds, polarity
0 = negative / 1 = positive); ``readers`` streams recordings from files (npz, npy, HDF5,
AEDAT4, text, and through its plugin table ``evt2`` / ``evt3`` Prophesee RAW and ``bags``
ROS 1 / ROS 2 bags) in bounded chunks; ``convert`` writes any of them to npz or the Event-LAB
HDF5 layout; ``live`` reads a live ``tcp://`` stream; ``synthetic`` generates the demo's
event-camera traverses in the Brisbane-Event-VPR layout.
"""

from eventgem_jax.events.container import TIME_UNITS, Events

__all__ = ["TIME_UNITS", "Events"]
