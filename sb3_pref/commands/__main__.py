"""``python -m sb3_pref.commands ...`` is ``sb3-pref ...``."""

import sys

from sb3_pref.commands.main import main

sys.exit(main())
