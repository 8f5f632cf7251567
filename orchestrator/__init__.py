"""Everything that turns a config into tracked results: data, training, studies, tuning, reports."""
