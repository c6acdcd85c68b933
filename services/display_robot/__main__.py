import sys

from services.display_robot.build import main

sys.exit(main())
