"""The command-line programs' code; ``apps/afar_*`` are thin launchers that call ``main()`` here."""
