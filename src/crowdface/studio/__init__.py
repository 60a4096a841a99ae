"""`crowdface studio`: a local web app (FastAPI routes over the typed crowd, pydantic bodies)."""
