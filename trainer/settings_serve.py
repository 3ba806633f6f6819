"""Settings of the trainer process (`whyte-trainer serve` and `run-once`)."""

from query.settings import register

register("trainer.area", "main", "Area name of the published model (`whyte/<site>/models/<area>`).")
register("trainer.days", 14, "Train on the last N closed days (the most recent one is held out "
         "to score the new model against the current one).")
register("trainer.on_day_closed", True,
         "Retrain when the store closes a day (event time: replays at any speed exercise it).")
register("trainer.retrain_hour", -1,
         "Also retrain every night at this local hour (0-23) by the wall clock; -1 = off.")
register("trainer.publish_if", "not-worse",
         "`not-worse`: publish only if the holdout RMSD is not worse than the current model's; "
         "`always`.")
register("trainer.tolerance", 0.0,
         "Relative slack for `not-worse` (0.05 = publish if at most 5 % worse).")
register("trainer.snapshot_dir", "var/whyte/snapshots",
         "Directory that keeps every published snapshot (`<area>/v000001.whyte`, ...).")
register("trainer.source", "bus",
         "Where the daily shards come from: `bus` (the store's queryable, any machine) or `local` "
         "(read the shard files under `store.data_dir`).")
