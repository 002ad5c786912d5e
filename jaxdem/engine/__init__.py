"""The engine: periodic/free space (`space`), Dense neighbour lists with cell lists
(`neighbors`), contact forces over them (`forces`), the velocity-Verlet step
(`integrate`) and jitted rollouts, chunked runs and ensembles (`rollout`)."""
