"""``python -m cmsnet_export`` is the ``cmsnet-export`` command."""

from .cli import main

main()
