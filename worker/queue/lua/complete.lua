-- KEYS: job, video. ARGV: P, id, token, now, expires_at, record_ttl_s, retention_ms, video.
local key = KEYS[1]
if not holds(key, ARGV[3]) then return 0 end
redis.call('SET', KEYS[2], ARGV[8], 'PX', ARGV[7])
local total = redis.call('HGET', key, 'progress_total')
redis.call('HSET', key, 'video_bytes', string.len(ARGV[8]), 'progress_step', total)
redis.call('HDEL', key, 'error_code', 'error_message')
finish(key, ARGV[2], 'succeeded', ARGV[4], ARGV[5], ARGV[6], '', '')
redis.call('ZADD', P .. 'expiring', ARGV[5], ARGV[2])
return 1
