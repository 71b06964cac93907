"""The live views of a flight: a web page (``web``) and a terminal view (``term``), both fed by
one source of frames (``view``: the station's state stream, or a recorded ``.tlog`` through
``replay``). docs/live-view.md."""
