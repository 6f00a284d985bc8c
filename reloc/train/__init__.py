"""`reloc-train`: every (submap, method) of a map trained with `ns-train`, then its 6DGS module
(`reloc-6dgs`), resumably and in parallel, on this machine or a Ray cluster; `RUNS/index.json`
records each run (`reloc.train.runs`) and `reloc-eval` and `reloc-demo` read it.

- Schedules come from the named profiles (`reloc.presets`: `cpu`, `paper`), rescaled by `steps`,
  with `schedule` overriding single fields.
- A run whose files say it is finished is skipped; an unfinished one resumes from its latest
  checkpoint (regsplatfacto's trainer continues it exactly as an uninterrupted run,
  `regsplatfacto.upstream.ResumingTrainer`); a failed attempt is retried `retries` times, each
  resuming, and a run that still fails is recorded with its log's tail while the others go on.
- Stopping (Ctrl-C) ends the running attempts between steps; finished runs stay finished.

`reloc.train.map.train_map` is the library entry; `reloc.train.runs` names the runs and reads
their state, `reloc.train.schedulers` places the attempts, `reloc.train.worker` runs one.
"""
