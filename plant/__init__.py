"""The model, the plants and the system seam. Importing the package installs the system
registry's default system's wire layout as the codec's default (:func:`plant.system.install_default`):
the transport layer below names no system."""

from skytow.plant.system import install_default as _install_default

_install_default()
