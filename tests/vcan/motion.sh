# The motion run inside the vcan test VM, sourced by /init (busybox sh) with the settings
# run.sh wrote to /motion.env:
#   MOTION_MODULES   the 9p and virtio modules, in the insmod order modorder.py computed
#   MOTION_IFACES    one vcan per configured bus, in configuration order
#   MOTION_CAN       the same as a --can argument (socketcan:vcan0,vcan1,...)
#   MOTION_OUT       host directory shared read-write (tag "out"): logs and summaries
#   MOTION_SEAM      the seam binary (host path)
#   MOTION_PY        the Python interpreter with numpy and seam_client (host path)
#   MOTION_POLICY    tests/vcan/policy.py (host path)
#   MOTION_CONFIG    the robot configuration TOML (host path)
#   MOTION_CONFIG_JSON  its `seam config show --json` (host path)
#   MOTION_KEY       the link key file (host path)
#   MOTION_PORT MOTION_METHOD MOTION_SECONDS MOTION_READY_TIMEOUT
# The host's root is mounted read-only at /host (tag "hostroot") and every program below
# runs in `chroot /host`, so the host's paths, interpreter and libraries work unchanged.

# Seconds since boot, for the phase timings.
up() { cut -d' ' -f1 /proc/uptime; }

motion() {
	. /motion.env
	local m t0 ok=0
	t0=$(up)
	echo "VCAN MOTION: start at ${t0} s"
	echo "VCAN MOTION: insmod $MOTION_MODULES"
	for m in $MOTION_MODULES; do
		# Already loaded (also needed by the CAN tests): /sys/module names use '_' for '-'.
		[ -d "/sys/module/$(echo "$m" | tr - _)" ] && continue
		insmod /lib/modules/$m.ko || { echo "VCAN MOTION: insmod $m failed"; return 1; }
	done
	mkdir -p /host
	mount -t 9p -o trans=virtio,version=9p2000.L,ro,msize=512000,cache=loose hostroot /host ||
		{ echo "VCAN MOTION: mounting the host's root over 9p failed"; return 1; }
	# A writable scratch directory inside the read-only host root: /tmp, unless the checkout
	# lives there (a tmpfs over /tmp would hide it), then /var/tmp.
	local scratch=/tmp
	case "$MOTION_OUT" in /tmp/*) scratch=/var/tmp ;; esac
	mount -t proc proc /host/proc && mount -t sysfs sysfs /host/sys &&
		mount -t devtmpfs devtmpfs /host/dev && mount -t tmpfs tmpfs "/host$scratch" ||
		{ echo "VCAN MOTION: mounts inside /host failed"; return 1; }
	mount -t 9p -o trans=virtio,version=9p2000.L,rw,msize=512000 out "/host$MOTION_OUT" ||
		{ echo "VCAN MOTION: mounting the output share failed"; return 1; }
	for i in $MOTION_IFACES; do
		if ! ip link show "$i" >/dev/null 2>&1; then
			ip link add dev "$i" type vcan || { echo "VCAN MOTION: ip link add $i failed"; return 1; }
		fi
		ip link set "$i" up || { echo "VCAN MOTION: ip link set $i up failed"; return 1; }
	done

	local H="/usr/bin/env -i PATH=/usr/local/bin:/usr/bin:/bin HOME=$scratch TMPDIR=$scratch RUST_LOG=info OPENBLAS_NUM_THREADS=1"
	local O="$MOTION_OUT"
	rm -f "/host$O/policy.ready" "/host$O/policy.stop"

	# The client first: importing numpy takes a while on an emulated CPU.
	chroot /host $H "$MOTION_PY" "$MOTION_POLICY" --addr "127.0.0.1:$MOTION_PORT" --key "$MOTION_KEY" \
		--config "$MOTION_CONFIG_JSON" --duration $((MOTION_SECONDS + 120)) \
		--ready "$O/policy.ready" --stop-file "$O/policy.stop" --connect-timeout $((MOTION_READY_TIMEOUT + 60)) \
		--out "$O/policy.json" >"/host$O/policy.log" 2>&1 &
	local policy_pid=$!
	local n=0
	while [ ! -f "/host$O/policy.ready" ]; do
		if ! kill -0 $policy_pid 2>/dev/null; then
			echo "VCAN MOTION: the policy client exited before it was ready"
			return 1
		fi
		n=$((n + 1))
		if [ $n -gt $((MOTION_READY_TIMEOUT * 2)) ]; then
			echo "VCAN MOTION: the policy client was not ready within ${MOTION_READY_TIMEOUT} s"
			kill $policy_pid
			return 1
		fi
		sleep 0.5
	done
	echo "VCAN MOTION: policy client ready at $(up) s ($(cat "/host$O/policy.ready"))"

	candump -L $MOTION_IFACES >/log/motion.log 2>/log/motion-candump.err &
	local candump_pid=$!
	renice -n -10 -p $candump_pid >/dev/null
	sleep 0.5
	kill -0 $candump_pid 2>/dev/null || { echo "VCAN MOTION: candump did not start: $(cat /log/motion-candump.err)"; return 1; }

	chroot /host $H "$MOTION_SEAM" drives --config "$MOTION_CONFIG" --can "$MOTION_CAN" \
		--duration $((MOTION_SECONDS + 120)) --json >"/host$O/drives.json" 2>"/host$O/drives.log" &
	local drives_pid=$!
	sleep 1
	kill -0 $drives_pid 2>/dev/null || { echo "VCAN MOTION: seam drives exited at once: $(tail -n 5 "/host$O/drives.log")"; return 1; }
	echo "VCAN MOTION: seam drives up at $(up) s; seam run --method $MOTION_METHOD --duration $MOTION_SECONDS"

	timeout $((MOTION_SECONDS + 120)) chroot /host $H "$MOTION_SEAM" run --config "$MOTION_CONFIG" \
		--method "$MOTION_METHOD" --can "$MOTION_CAN" --upstream "udp:127.0.0.1:$MOTION_PORT" \
		--key "$MOTION_KEY" --duration "$MOTION_SECONDS" --json >"/host$O/run.json" 2>"/host$O/run.log"
	local run_rc=$?
	echo "VCAN MOTION: seam run exited with $run_rc at $(up) s"

	touch "/host$O/policy.stop"
	n=0
	while kill -0 $policy_pid 2>/dev/null && [ $n -lt 40 ]; do
		sleep 0.25
		n=$((n + 1))
	done
	kill $policy_pid 2>/dev/null
	wait $policy_pid
	local policy_rc=$?
	sleep 0.5
	kill $candump_pid
	wait $candump_pid
	cp /log/motion.log "/host$O/motion-candump.log" || { echo "VCAN MOTION: copying the candump log failed"; return 1; }

	# The CAN e-stop (--estop can:0:0x0F0:600), with the drives still up and no policy: a
	# safety relay sends 0x0F0 with byte 0 = 0x00 (released) as fast as cansend goes (every
	# 0.1-0.2 s under emulation) for 4 s of uptime; then it reports pressed (0x01), or falls
	# silent. Either is the e-stop, some 4 s into the run.
	local first="${MOTION_IFACES%% *}" estop_case relay_pid
	for estop_case in press silent; do
		(
			until_s=$(awk '{print $1 + 4}' /proc/uptime)
			while [ "$(awk -v e="$until_s" '{print ($1 < e)}' /proc/uptime)" = 1 ]; do
				cansend "$first" 0F0#00
				sleep 0.05
			done
			if [ "$estop_case" = press ]; then
				while :; do cansend "$first" 0F0#01; sleep 0.05; done
			fi
		) &
		relay_pid=$!
		timeout 90 chroot /host $H "$MOTION_SEAM" run --config "$MOTION_CONFIG" --method "$MOTION_METHOD" \
			--can "$MOTION_CAN" --upstream "udp:127.0.0.1:$((MOTION_PORT + 1))" --key "$MOTION_KEY" \
			--duration 8 --estop can:0:0x0F0:600 --json \
			>"/host$O/estop-$estop_case.json" 2>"/host$O/estop-$estop_case.log"
		echo "VCAN MOTION: e-stop run ($estop_case) exited with $? at $(up) s"
		kill $relay_pid 2>/dev/null
		wait $relay_pid 2>/dev/null
	done

	kill -TERM $drives_pid 2>/dev/null
	wait $drives_pid
	local drives_rc=$?
	echo "VCAN MOTION: policy exited with $policy_rc, seam drives with $drives_rc," \
		"candump logged $(wc -l </log/motion.log) frames; done at $(up) s ($(echo "$(up) $t0" | awk '{printf "%.1f", $1 - $2}') s)"
	sync
	[ $run_rc -eq 0 ] && [ $policy_rc -eq 0 ] && [ $drives_rc -eq 0 ] && [ -s /log/motion.log ] && ok=1
	[ $ok -eq 1 ]
}
