import sys

from anymate_data.cli.app import main

sys.exit(main())
