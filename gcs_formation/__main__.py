import sys

from gcs_formation.cli import main

sys.exit(main())
