"""``python -m zenvio.cli ARGS`` = ``zenvio ARGS``."""
import sys

from zenvio.cli.main import main

sys.exit(main())
