# The semmap CLI is added here once its sources exist.
