"""Job execution: the JSON job contract, thin tasks, the Celery and local executors, artifact storage."""
