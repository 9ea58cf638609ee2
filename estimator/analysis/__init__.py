"""Research analyses: the tool-data ceiling, paired comparisons, dataset inspection."""
