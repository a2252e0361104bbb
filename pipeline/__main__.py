import sys

from elastomap.pipeline.cli import main

sys.exit(main())
