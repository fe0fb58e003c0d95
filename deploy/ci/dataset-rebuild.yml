# A scheduled dataset rebuild as a CI job (GitHub Actions; copy to .github/workflows/ of
# the lab's repository). It needs a self-hosted runner whose disk keeps the checkout, and
# with it the build root (`build/`, inside the project as every manifest's must be),
# between runs: `clean: false` keeps both, so only new captures are processed. Exit codes
# as deploy/rebuild.sh maps them: a failed job is bad input (1) or a failed stage (2).
name: dataset rebuild
on:
  schedule:
    - cron: "0 2 * * *"
  workflow_dispatch: {}
# One rebuild at a time; a second waits rather than cancelling the one at work.
concurrency:
  group: dataset-rebuild
  cancel-in-progress: false
jobs:
  rebuild:
    runs-on: [self-hosted, linux]
    timeout-minutes: 720
    steps:
      - uses: actions/checkout@v4
        with:
          clean: false
      - name: build the pipeline
        run: cargo build --release --workspace --bins --locked
      - name: pipeline run
        run: deploy/rebuild.sh -p target/release/pipeline -m manifests/lab.toml
      - name: keep the run report
        if: always()
        uses: actions/upload-artifact@v4
        with:
          name: last-run
          path: build/reports/last-run.json
