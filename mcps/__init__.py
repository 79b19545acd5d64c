"""anesthesia-mcps: closed-loop propofol anaesthesia as a medical cyber-physical system.

`mcps.core` is the foundation, `mcps.app` the application on top of devices, controller and recorder."""
from mcps.core import __version__  # noqa: F401
