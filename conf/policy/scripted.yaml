# ACT's scripted expert for each episode's seed, executed open-loop (vidar.policies.scripted.ScriptedPolicy).
name: scripted
chunk: 100          # steps executed open-loop per act() call; null = the whole trajectory at once
