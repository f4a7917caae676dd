"""The bookkeeping of campaigns (sweeps and Monte Carlo): the append-only results dataset
(:mod:`.dataset`), the engines that run many runs with bounded submission
(:mod:`.engines`) and the columns summaries read from it (:mod:`.columns`)."""
