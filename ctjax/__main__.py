"""``python -m ctjax ...``: the same command line as the ``ctjax`` script."""

from ._cli.main import main

raise SystemExit(main())
