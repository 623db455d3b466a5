"""The robot-facing HTTP service: the agent behind a JSON API, with dynamic batching.

    python -m sinvig_jax.serve --checkpoint workdirs/tabletop_r0          # http://127.0.0.1:8000/docs

- `batcher.Batcher`: the model-worker threads (or, `processes=N`, worker processes pinned to a core
  each) that own the agent and answer the queries of all HTTP requests in batched role calls
  (`max_batch=1`: batching off).
- `app.create_app(batcher, limits, api_key=)`: the FastAPI app (routes and error codes in its docstring).
- `server`: the command line, and `ServerThread` (the app in a background thread, for tests and apps).
- Clients: `sinvig_jax.client.Client` (Python), or curl (README).
"""
