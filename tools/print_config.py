"""Print a config with every _BASE_CONFIG_ and --set override applied (works from any cwd).

    python tools/print_config.py cfgs/dataset_configs/ev_waymo_dataset.yaml --set EVENTS.NUM_BINS 4

A bad config prints one `error: ...` line naming the file and the key, and exits with code 2.
"""

from pcdet_ev.config import main

if __name__ == "__main__":
    main()
