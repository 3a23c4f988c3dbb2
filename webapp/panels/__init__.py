"""The GUI: small panels that build viser handles and bind their callbacks to the lab.

Callbacks only check a widget's value (:mod:`~webapp.panels.widgets`: clamp or refuse it, with
a notification) and post a command to the lab; the presenter thread calls
:meth:`~webapp.panels.window.LabPanels.show` with each new snapshot, and each panel shows its part.
"""
