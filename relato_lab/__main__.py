import sys

from relato_lab.cli import main

sys.exit(main())
