-- KEYS: the six job keys, then video:<id>, expiring. ARGV: id, token, now, expires_at, record_ttl_s,
-- retention_ms, video.
if not holds(ARGV[2]) then return 0 end
redis.call('SET', KEYS[7], ARGV[7], 'PX', ARGV[6])
local total = redis.call('HGET', JOB, 'progress_total')
redis.call('HSET', JOB, 'video_bytes', string.len(ARGV[7]), 'progress_step', total)
redis.call('HDEL', JOB, 'error_code', 'error_message')
finish(ARGV[1], 'succeeded', ARGV[3], ARGV[4], ARGV[5], '', '')
redis.call('ZADD', KEYS[8], ARGV[4], ARGV[1])
return 1
