"""`python -m diffcapture.cli`, the same as the `diffcapture` command."""

import sys

from diffcapture.cli import main

sys.exit(main())
