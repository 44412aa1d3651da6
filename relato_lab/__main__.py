import sys

from relato_core.cli import main

sys.exit(main())
