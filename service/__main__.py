import sys

from facestream.service.cli import main

sys.exit(main())
